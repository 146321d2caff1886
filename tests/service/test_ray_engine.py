"""`larpose serve --engine ray`: two local Ray Serve replicas answer as the uvicorn engine's app does.

One module-scoped server (a local Ray instance with 2 replicas, one onnxruntime thread each; about
15-30 s to start on two cores); the replica planning and the readiness hook are tested without Ray.
Ray itself is never imported into the test process (its import warns, and warnings are errors here).
"""

import importlib.util
from collections.abc import Iterator
from pathlib import Path

import anyio
import httpx
import pytest

from larpose.cli import main as larpose_main
from service.ray_engine import REPLICA_HEADER, ReplicaPlan, replica_threads
from tests.service.conftest import larpose_serve, make_settings, running_app

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="the ray extra is not installed")
CLIENTS = 4
REQUESTS_PER_CLIENT = 6
READY_TIMEOUT_S = 240


@pytest.fixture(scope="module")
def ray_server(tiny_bundle: Path) -> Iterator[str]:
    """A real `larpose serve --engine ray --replicas 2`; ready only once both replicas are."""
    with larpose_serve(tiny_bundle, "--engine", "ray", "--replicas", "2", "--threads", "1",
                       ready_timeout_s=READY_TIMEOUT_S) as served:
        yield served.base


def _single(response: httpx.Response, name: str) -> str:
    values = response.headers.get_list(name)
    assert len(values) == 1, f"{name}: {values}"
    return values[0]


@needs_ray
@pytest.mark.anyio
async def test_two_replicas_answer_concurrent_clients_with_the_uvicorn_engines_poses(ray_server, tiny_bundle,
                                                                                    sample_png):
    params = {"iterations": 2}
    answers: list[httpx.Response] = []

    async def client() -> None:
        async with httpx.AsyncClient(base_url=ray_server, timeout=60) as http:
            for _ in range(REQUESTS_PER_CLIENT):
                answers.append(await http.post("/v1/localize", params=params, content=sample_png,
                                               headers={"content-type": "image/png"}))

    async with anyio.create_task_group() as group:
        for _ in range(CLIENTS):
            group.start_soon(client)
    # 4 clients against 2 replicas of 3 gate slots each: Ray hands a replica no more than its gate admits, so
    # none answers 503 `overloaded` while the other has room (as when Ray's lagging load view overfilled one),
    # and its proxy holds up to 6 unassigned requests, so it drops none of the 4 either.
    assert [r.status_code for r in answers] == [200] * CLIENTS * REQUESTS_PER_CLIENT, \
        [r.text for r in answers if r.status_code != 200][:2]
    replicas = {_single(r, REPLICA_HEADER) for r in answers}
    assert len(replicas) == 2, replicas  # both replicas took part
    async with running_app(make_settings(tiny_bundle)) as uvicorn_app:
        expected = (await uvicorn_app.client.post("/v1/localize", params=params, content=sample_png,
                                                  headers={"content-type": "image/png"})).json()
    for response in answers:
        body = response.json()
        assert _single(response, "x-request-id") == body["request_id"]
        for key in ("pose", "apr_pose", "scene", "iterations", "start", "convergence", "bundle_id"):
            assert body[key] == expected[key], key


@needs_ray
@pytest.mark.anyio
async def test_errors_and_routes_are_the_uvicorn_engines(ray_server, tiny_bundle, sample_png):
    cases = [
        ("POST", "/v1/localize", {"content": b"not an image", "headers": {"content-type": "text/plain"}}),
        ("POST", "/v1/localize", {"params": {"iterations": 99}, "content": sample_png,
                                  "headers": {"content-type": "image/png"}}),
        ("POST", "/v1/localize", {"params": {"scene": "moon"}, "content": sample_png,
                                  "headers": {"content-type": "image/png"}}),
        ("GET", "/no/such/route", {}),
        ("GET", "/v1/model", {}),
        ("GET", "/readyz", {}),
        ("GET", "/v2/health/ready", {}),
        ("GET", "/v2/models/larpose/ready", {}),
    ]
    async with running_app(make_settings(tiny_bundle)) as uvicorn_app, \
            httpx.AsyncClient(base_url=ray_server, timeout=30) as ray_http:
        for method, path, kwargs in cases:
            got = await ray_http.request(method, path, **kwargs)
            want = await uvicorn_app.client.request(method, path, **kwargs)
            assert (got.status_code, got.headers["content-type"] if got.content else None) == \
                (want.status_code, want.headers["content-type"] if want.content else None), path
            _single(got, REPLICA_HEADER)
            if got.headers.get("content-type") == "application/problem+json":
                g, w = got.json(), want.json()
                assert (g["code"], g["status"], g["title"]) == (w["code"], w["status"], w["title"]), path
                assert g["request_id"] == _single(got, "x-request-id")
            elif path == "/v1/model":
                assert got.json() == want.json()


@pytest.mark.anyio
async def test_readiness_waits_for_the_fleet(tiny_bundle):
    """The hook the Ray engine gives create_app: while it names a reason, every readiness route is 503."""
    reasons = ["1 of 2 replicas ready (1 running, 1 starting)", None]

    async def fleet() -> str | None:
        return reasons[0]

    from service.app import create_app

    app = create_app(make_settings(tiny_bundle), fleet_readiness=fleet)
    async with app.router.lifespan_context(app) as state:
        async def with_state(scope, receive, send):
            await app({**scope, "state": dict(state)}, receive, send)

        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=with_state), base_url="http://x") as http:
            readyz = await http.get("/readyz")
            assert readyz.status_code == 503 and readyz.json()["code"] == "not_ready"
            assert readyz.json()["detail"] == reasons[0]
            for path in ("/v2/health/ready", "/v2/models/larpose/ready", "/v2/models/larpose/versions/1/ready"):
                assert (await http.get(path)).status_code == 503, path
            assert (await http.get("/healthz")).status_code == 200  # alive all the same
            reasons.pop(0)
            assert (await http.get("/readyz")).status_code == 200
            assert (await http.get("/v2/health/ready")).status_code == 200


def test_replica_plan_fixed_and_autoscaling():
    settings = make_settings(Path("unused"), threads=None, max_queued=3)
    fixed = ReplicaPlan(replicas=2).deployment_options(settings, cpus=8)
    assert fixed["num_replicas"] == 2 and "autoscaling_config" not in fixed
    assert fixed["max_ongoing_requests"] == settings.inference_concurrency + settings.max_queued
    assert fixed["max_queued_requests"] == 2 * (settings.inference_concurrency + settings.max_queued)
    assert fixed["backpressure_config"] == {"status_code": 503, "retry_after_s": settings.retry_after_s}
    assert fixed["graceful_shutdown_timeout_s"] == settings.shutdown_timeout_s
    scaled = ReplicaPlan(replicas=2, min_replicas=1, max_replicas=4, target_ongoing_requests=3).deployment_options(
        settings, cpus=8)
    assert "num_replicas" not in scaled
    assert scaled["max_queued_requests"] == 4 * scaled["max_ongoing_requests"]  # the most replicas' gates
    assert scaled["autoscaling_config"] == {"min_replicas": 1, "max_replicas": 4, "initial_replicas": 2,
                                            "target_ongoing_requests": 3}
    # More replicas than cores: one thread each, and an equal share of the CPUs reserved, so all fit.
    crowded = ReplicaPlan(replicas=4).deployment_options(settings, cpus=2)
    assert crowded["ray_actor_options"]["num_cpus"] == 0.5
    assert replica_threads(settings, 4, cpus=2) == 1
    assert replica_threads(make_settings(Path("unused"), threads=3), 4, cpus=2) == 3
    for bad in ({"replicas": 0}, {"replicas": 2, "min_replicas": 3}, {"replicas": 3, "max_replicas": 2},
                {"target_ongoing_requests": 0}):
        with pytest.raises(ValueError):
            ReplicaPlan(**bad)


@pytest.mark.parametrize("argv, message", [
    (["serve", "--engine", "ray", "--workers", "2"], "--workers: only with --engine uvicorn"),
    (["serve", "--engine", "ray", "--max-connections", "9"], "--max-connections: only with --engine uvicorn"),
    (["serve", "--engine", "ray", "--http", "h11"], "--http: only with --engine uvicorn"),
    (["serve", "--replicas", "2"], "--replicas: only with --engine ray"),
    (["serve", "--engine", "ray", "--replicas", "3", "--max-replicas", "2"], "max replicas (2)"),
])
@needs_ray
def test_rejects_flags_of_the_other_engine(argv, message, capsys):
    assert larpose_main(argv) == 1
    assert message in capsys.readouterr().err
