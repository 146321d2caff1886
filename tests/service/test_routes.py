"""Health, model metadata, metrics and the benchmark route, in process."""

import json

import anyio

import pytest

from larpose.bundle import BundleManifest
from service.settings import DEFAULT_BUNDLE_DIR
from tests.service.conftest import copy_bundle, make_settings, metric_samples, running_app

pytestmark = pytest.mark.anyio

PNG = {"content-type": "image/png"}


async def test_health_routes(shared_app):
    c = shared_app.client
    assert (await c.get("/healthz")).json() == {"status": "ok"}
    ready = await c.get("/readyz")
    assert ready.json() == {"status": "ready", "bundle_id": shared_app.service.localizer.manifest.bundle_id}
    for path in ("/v2/health/live", "/v2/health/ready", "/v2/models/larpose/ready"):
        r = await c.get(path)
        assert (r.status_code, r.content) == (200, b"")


async def test_not_ready_answers_503(shared_app):
    shared_app.service.ready = False
    try:
        assert (await shared_app.client.get("/v2/health/ready")).status_code == 503
        assert (await shared_app.client.get("/v2/models/larpose/ready")).status_code == 503
        r = await shared_app.client.get("/readyz")
        assert (r.status_code, r.json()["code"]) == (503, "not_ready")
    finally:
        shared_app.service.ready = True


async def test_model_routes(shared_app, tiny_bundle):
    c = shared_app.client
    manifest = (await c.get("/v1/model")).json()
    stored = BundleManifest.model_validate_json((tiny_bundle / "manifest.json").read_text())
    assert manifest["versions"] == {} and stored.versions  # no exact versions without details
    assert manifest["samples"] == [{"file": s.file, "scene": s.scene, "t": None, "q": None} for s in stored.samples]
    assert {k: v for k, v in manifest.items() if k not in ("versions", "samples")} == \
        stored.model_dump(mode="json", exclude={"versions", "samples"})
    server = (await c.get("/v2")).json()
    assert server["name"] == "larpose" and server["extensions"] == ["binary_tensor_data"]
    model = (await c.get("/v2/models/larpose")).json()
    assert model["bundle_id"] == manifest["bundle_id"]
    assert [o["name"] for o in model["outputs"]] == ["pose", "apr_pose", "scene_id", "scene_confidence"]
    r = await c.get("/v2/models/other")
    assert (r.status_code, r.json()["code"]) == (404, "not_found")
    assert r.json()["error"] == "no model named 'other'; this server serves 'larpose'"


async def test_openapi_documents_units(shared_app):
    schema = (await shared_app.client.get("/openapi.json")).json()
    pose = schema["components"]["schemas"]["PoseOut"]["properties"]
    assert "metres" in pose["position_m"]["description"]
    assert "camera-to-world" in pose["quaternion_wxyz"]["description"]
    body = schema["paths"]["/v1/localize"]["post"]["requestBody"]["content"]
    assert set(body) == {"multipart/form-data", "image/jpeg", "image/png", "image/webp"}
    params = {p["name"]: p for p in schema["paths"]["/v1/localize"]["post"]["parameters"]}
    prior = params["prior_pose"]["description"]
    assert "camera-to-world" in prior and "world frame, metres" in prior and "w first" in prior
    convergence = schema["components"]["schemas"]["ConvergenceOut"]["properties"]
    assert "metres" in convergence["last_step_m"]["description"]
    assert "degrees" in convergence["last_step_deg"]["description"]


async def test_metrics_count_requests_and_stages(shared_app, sample_png):
    c = shared_app.client
    before = metric_samples((await c.get("/metrics")).text)
    assert (await c.post("/v1/localize", params={"iterations": 3}, content=sample_png, headers=PNG)).status_code == 200
    assert (await c.post("/v1/localize", params={"scene": "nope"}, content=b"x", headers=PNG)).status_code == 422
    after = metric_samples((await c.get("/metrics")).text)

    def delta(name, **labels):
        key = (name, tuple(sorted(labels.items())))
        return after.get(key, 0.0) - before.get(key, 0.0)

    route = {"route": "/v1/localize", "method": "POST"}
    assert delta("larpose_http_requests_total", status="200", **route) == 1
    assert delta("larpose_http_requests_total", status="422", **route) == 1
    assert delta("larpose_stage_duration_seconds_count", stage="refine") == 3
    assert delta("larpose_stage_duration_seconds_count", stage="total") == 1
    assert delta("larpose_stage_duration_seconds_count", stage="decode") == 1
    assert delta("larpose_rejections_total", reason="unknown_scene") == 1
    assert after[("larpose_http_requests_in_flight", ())] == 1  # the scrape itself
    assert after[("larpose_inference_slots_in_use", ())] == 0
    assert after[("process_resident_memory_bytes", ())] > 0
    bundle_id = shared_app.service.localizer.manifest.bundle_id
    assert any(name == "larpose_bundle_info" and ("bundle_id", bundle_id) in labels for name, labels in after)
    assert after[("larpose_workers_ready", ())] == 1


async def test_two_apps_have_separate_registries(shared_app, tiny_bundle, sample_png):
    async with running_app(make_settings(tiny_bundle, warmup_runs=0)) as other:
        assert (await other.client.post("/v1/localize", content=sample_png, headers=PNG)).status_code == 200
        samples = metric_samples((await other.client.get("/metrics")).text)
    key = ("larpose_http_requests_total", (("method", "POST"), ("route", "/v1/localize"), ("status", "200")))
    assert samples[key] == 1


async def test_benchmark_on_the_bundle_sample(shared_app):
    r = await shared_app.client.post("/v1/benchmark", params=[("repeats", 3), ("warmup", 1), ("iterations", 2),
                                                               ("iterations", 0)])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["image"] == "samples/aisle-000.png"
    assert body["threads"] == 1 and body["workers"] == 1
    assert [case["iterations"] for case in body["cases"]] == [0, 2]
    zero, two = body["cases"]
    assert set(zero["stages"]) == {"preprocess", "apr", "total"}
    assert set(two["stages"]) == {"preprocess", "apr", "refine", "refine_step", "total"}
    assert two["stages"]["refine_step"]["count"] == 6 and two["stages"]["total"]["count"] == 3
    for case in body["cases"]:
        assert case["repeats"] == 3 and case["warmup"] == 1
        for stats in case["stages"].values():
            order = [stats[k] for k in ("min_ms", "p50_ms", "p90_ms", "p95_ms", "p99_ms", "max_ms")]
            assert order == sorted(order) and stats["std_ms"] >= 0
            assert stats["min_ms"] <= stats["mean_ms"] <= stats["max_ms"]
        total = case["stages"]["total"]
        assert case["throughput_per_s"] == pytest.approx(1e3 / total["mean_ms"], rel=1e-6)
    assert body["memory"]["rss_bytes"] > 0


async def test_benchmark_on_an_upload_with_a_scene(shared_app, sample_png):
    r = await shared_app.client.post("/v1/benchmark", params={"repeats": 1, "warmup": 0, "scene": "checkout"},
                                     files={"image": ("q.png", sample_png, "image/png")})
    assert r.status_code == 200, r.text
    assert r.json()["image"] == "upload" and r.json()["scene"] == "checkout"
    assert [case["iterations"] for case in r.json()["cases"]] == [0, 2]  # 0 and the bundle default


@pytest.mark.parametrize(
    ("params", "code"),
    [({"repeats": 11}, "validation_error"), ({"iterations": list(range(9))}, "validation_error"), ({"repeats": 0}, "validation_error"),
     ({"iterations": 9}, "iterations_out_of_range"), ({"scene": "x"}, "unknown_scene")],
)
async def test_benchmark_bounds(shared_app, params, code):
    r = await shared_app.client.post("/v1/benchmark", params=params)
    assert (r.status_code, r.json()["code"]) == (422, code)


async def test_benchmark_one_at_a_time(shared_app):
    slot = shared_app.service.benchmark_slot
    await slot.acquire()
    try:
        r = await shared_app.client.post("/v1/benchmark", params={"repeats": 1})
    finally:
        slot.release()
    assert (r.status_code, r.json()["code"], r.headers["retry-after"]) == (503, "benchmark_busy", "1")
    assert (await shared_app.client.post("/v1/benchmark", params={"repeats": 1, "warmup": 0})).status_code == 200


async def test_benchmark_token(tiny_bundle):
    async with running_app(make_settings(tiny_bundle, warmup_runs=0, benchmark_token="s3cret")) as app:
        params = {"repeats": 1, "warmup": 0, "iterations": 0}
        missing = await app.client.post("/v1/benchmark", params=params)
        wrong = await app.client.post("/v1/benchmark", params=params, headers={"authorization": "Bearer nope"})
        right = await app.client.post("/v1/benchmark", params=params, headers={"authorization": "Bearer s3cret"})
    for r in (missing, wrong):
        assert (r.status_code, r.json()["code"], r.headers["www-authenticate"]) == (401, "unauthorized", "Bearer")
        assert "s3cret" not in r.text
    assert right.status_code == 200


async def test_benchmark_disabled_beyond_loopback_without_token(tiny_bundle):
    async with running_app(make_settings(tiny_bundle, warmup_runs=0, host="0.0.0.0")) as app:
        r = await app.client.post("/v1/benchmark", params={"repeats": 1})
        assert (r.status_code, r.json()["code"]) == (403, "benchmark_disabled")
        assert "LARPOSE_BENCHMARK_TOKEN" in r.json()["detail"]
        assert (await app.client.get("/readyz")).status_code == 200


async def test_settings_reach_the_sessions(tiny_bundle):
    async with running_app(make_settings(tiny_bundle, warmup_runs=0, threads=2, max_iterations=1)) as app:
        assert app.service.localizer.threads == 2
        r = await app.client.post("/v1/localize", params={"iterations": 2}, content=b"x", headers=PNG)
        assert r.json()["detail"] == "iterations must be between 0 and 1, got 2"
        assert json.loads((await app.client.get("/v1/model")).text)["max_iterations"] == 5  # the manifest's own


@pytest.mark.parametrize(
    ("headers", "code"),
    [({"origin": "http://evil.example"}, "cross_origin"), ({"origin": "null"}, "cross_origin"),
     ({"sec-fetch-site": "cross-site"}, "cross_origin"), ({"sec-fetch-site": "same-site"}, "cross_origin"),
     ({"host": "evil.example"}, "foreign_host"), ({"host": "rebound.example:8000"}, "foreign_host")],
)
async def test_benchmark_refuses_other_sites(shared_app, headers, code):
    r = await shared_app.client.post("/v1/benchmark", params={"repeats": 1, "warmup": 0}, headers=headers)
    assert (r.status_code, r.json()["code"]) == (403, code)


@pytest.mark.parametrize("headers", [{"origin": "http://127.0.0.1"}, {"sec-fetch-site": "same-origin"},
                                     {"sec-fetch-site": "none"}, {"host": "localhost:8000"}, {"host": "[::1]:8000"}])
async def test_benchmark_allows_its_own_pages_and_loopback_names(shared_app, headers):
    r = await shared_app.client.post("/v1/benchmark", params={"repeats": 1, "warmup": 0, "iterations": 0},
                                     headers=headers)
    assert r.status_code == 200, r.text


async def test_cross_origin_refused_with_a_token_too(tiny_bundle):
    async with running_app(make_settings(tiny_bundle, warmup_runs=0, benchmark_token="s3cret", host="0.0.0.0")) as app:
        r = await app.client.post("/v1/benchmark", params={"repeats": 1},
                                  headers={"authorization": "Bearer s3cret", "origin": "http://evil.example"})
    assert (r.status_code, r.json()["code"]) == (403, "cross_origin")


async def _trickle(started: anyio.Event, finish: anyio.Event, data: bytes):
    """A request body that sends its first byte, then waits for `finish` before the rest."""
    yield data[:1]
    started.set()
    await finish.wait()
    yield data[1:]


async def test_benchmark_slot_is_taken_after_the_body(shared_app, sample_png):
    started, finish = anyio.Event(), anyio.Event()
    params = {"repeats": 1, "warmup": 0, "iterations": 0}
    results = {}

    async def slow_upload():
        results["slow"] = await shared_app.client.post("/v1/benchmark", params=params, headers=PNG,
                                                       content=_trickle(started, finish, sample_png))

    with anyio.fail_after(60):
        async with anyio.create_task_group() as tg:
            tg.start_soon(slow_upload)
            await started.wait()
            other = await shared_app.client.post("/v1/benchmark", params=params)
            finish.set()
    assert other.status_code == 200, other.text  # not 503 benchmark_busy while the upload trickles
    assert results["slow"].status_code == 200, results["slow"].text


async def test_full_gate_answers_before_reading_the_body(shared_app, sample_png):
    gate = shared_app.service.gate
    started, finish = anyio.Event(), anyio.Event()
    taken = 0
    while gate.try_acquire():
        taken += 1
    try:
        with anyio.fail_after(30):
            r = await shared_app.client.post("/v1/localize", headers=PNG, content=_trickle(started, finish, sample_png))
    finally:
        for _ in range(taken):
            gate.release()
        finish.set()
    assert (r.status_code, r.json()["code"]) == (503, "overloaded")
    assert not started.is_set()  # the body was never read


def _strings(value):
    if isinstance(value, dict):
        return [s for v in value.values() for s in _strings(v)]
    if isinstance(value, list):
        return [s for v in value for s in _strings(v)]
    return [value] if isinstance(value, str) else []


@pytest.mark.parametrize("details", ["setting", "token"])
async def test_model_details_without_machine_paths(details, tmp_path):
    # A bundle whose metrics name the build machine's dataset folder.
    default = BundleManifest.model_validate_json((DEFAULT_BUNDLE_DIR / "manifest.json").read_text())
    bundle = copy_bundle(DEFAULT_BUNDLE_DIR, tmp_path / "bundle",
                         metrics=dict(default.metrics, dataset="/home/builder/data/synth"))
    stored = BundleManifest.model_validate_json((bundle / "manifest.json").read_text())
    assert any(s.startswith("/") for s in _strings(stored.model_dump(mode="json")))
    extra = {"model_details": True} if details == "setting" else {"benchmark_token": "s3cret"}
    async with running_app(make_settings(bundle, warmup_runs=0, **extra)) as app:
        public = (await app.client.get("/v1/model")).json()
        shown = (await app.client.get("/v1/model", headers={"authorization": "Bearer s3cret"})).json()
    for manifest in (public, shown):
        assert not [s for s in _strings(manifest) if s.startswith("/")]
    assert shown["versions"] == stored.versions
    assert [(s["t"], s["q"]) for s in shown["samples"]] == [(list(s.t), list(s.q)) for s in stored.samples]
    if details == "token":
        assert public["versions"] == {} and all(s["t"] is None for s in public["samples"])


async def test_scene_map_and_sample_images(shared_app, tiny_bundle):
    from larpose.scene_map import SceneMap, load_scene_map

    c = shared_app.client
    manifest = shared_app.service.localizer.manifest
    assert (await c.get("/v1/model")).json()["scene_map"]["file"] == "scene_map.json"
    r = await c.get("/v1/model/map")
    assert SceneMap.model_validate(r.json()) == load_scene_map(tiny_bundle, manifest.scene_map)
    assert set(r.json()["scenes"]) == set(manifest.scenes) and len(r.content) < 5000
    for sample in manifest.samples:
        r = await c.get(f"/v1/model/samples/{sample.file.split('/')[-1]}")
        assert (r.status_code, r.headers["content-type"]) == (200, "image/png")
        assert r.content == (tiny_bundle / sample.file).read_bytes()
    for name in ("nope.png", "..%2Fmanifest.json", "manifest.json"):
        r = await c.get(f"/v1/model/samples/{name}")
        assert (r.status_code, r.json()["code"]) == (404, "not_found")


async def test_a_bundle_without_a_scene_map_answers_404(tmp_path):
    bundle = copy_bundle(DEFAULT_BUNDLE_DIR, tmp_path / "bundle", scene_map=False)
    async with running_app(make_settings(bundle, max_body_bytes=10 * 1024 * 1024)) as app:
        assert (await app.client.get("/v1/model")).json()["scene_map"] is None
        r = await app.client.get("/v1/model/map")
        assert (r.status_code, r.json()["code"]) == (404, "not_found")
        assert "larpose data map" in r.json()["detail"]


async def test_page_and_offline_docs_are_served_from_the_package(shared_app):
    c = shared_app.client
    page = await c.get("/")
    assert page.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in page.headers["content-security-policy"]
    for asset in ("/web/app.js", "/web/app.css"):
        assert f'"{asset}"' in page.text and (await c.get(asset)).status_code == 200
    for path, assets in (("/docs", ("swagger-ui-bundle.js", "swagger-ui.css")), ("/redoc", ("redoc.standalone.js",))):
        html = (await c.get(path)).text
        assert "https://" not in html and "http://" not in html  # no CDN
        for asset in assets:
            assert f"/static-offline-docs/{asset}" in html
            assert (await c.get(f"/static-offline-docs/{asset}")).status_code == 200
