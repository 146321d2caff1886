"""`larpose serve --engine ray`: the same FastAPI app as N Ray Serve replicas (the ``ray`` extra).

Each replica is a Ray Serve deployment replica whose ingress is ``create_app(settings)``
(``serve.ingress``, built in the replica by ``__serve_build_asgi_app__``): it loads, verifies and
warms the bundle once in its lifespan, with onnxruntime intra-op threads sized to its share of the
cores, and answers every route exactly as the uvicorn engine does, plus the header
``x-larpose-replica`` naming the replica. Ray's HTTP proxy (a uvicorn of its own) listens on
``host:port`` and balances requests over the replicas (power of two choices on requests in flight).
A replica holds at most what its inference gate admits (``max_ongoing_requests``; a replica at that
bound rejects and Ray's router tries another), so requests wait in Ray's proxy while every replica is
full, up to ``max_queued_requests`` (the fleet's gate capacity); beyond that the proxy answers 503 with
Retry-After itself.

Readiness (``/readyz``, ``/v2/health/ready``) holds only when this replica is ready *and* every
replica of the deployment is: the answering replica asks the Serve controller, so a client never
sees "ready" while a replica is still loading. Ray starts a replica's traffic only after its
lifespan finished, so a request never reaches a replica that is still loading.

Ray is imported only where it runs (the driver, the replicas), so the planning code here imports
without it. The bundle folder must be readable at the same path on every node (a shared, read-only volume on
a cluster); the sessions and everything else are per replica.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
from dataclasses import dataclass

import anyio
import psutil
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.middleware import REQUEST_ID_HEADER
from service.settings import Settings

log = logging.getLogger(__name__)

APP_NAME = "larpose"
"""The Serve application's name (``serve status``, ``serve.delete``)."""
REPLICA_HEADER = "x-larpose-replica"
"""Response header naming the replica that answered (its Serve replica id)."""
PROXY_READY_S = 30
"""Seconds Ray's proxy may take to answer a readiness check (Ray's default 5;
``RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S`` in the environment wins)."""


@dataclass(frozen=True)
class ReplicaPlan:
    """How many replicas and how big, from the flags.

    replicas: the count started (fixed unless min_replicas < max_replicas). min_replicas,
    max_replicas: autoscaling bounds (both default to `replicas`: no autoscaling).
    target_ongoing_requests: Ray's autoscaling target, requests in flight per replica.
    address: an existing Ray cluster ("auto", "ray://host:10001", ...); None starts a local instance.
    """

    replicas: int = 1
    min_replicas: int | None = None
    max_replicas: int | None = None
    target_ongoing_requests: float = 2.0
    address: str | None = None

    def __post_init__(self) -> None:
        low, high = self.bounds
        if not 1 <= self.replicas or not 0 <= low <= self.replicas <= high:
            raise ValueError(f"need 0 <= min replicas ({low}) <= replicas ({self.replicas}) <= max replicas ({high}),"
                             " and replicas >= 1")
        if self.target_ongoing_requests <= 0:
            raise ValueError(f"target ongoing requests must be positive, got {self.target_ongoing_requests}")

    @property
    def bounds(self) -> tuple[int, int]:
        low = self.replicas if self.min_replicas is None else self.min_replicas
        high = max(self.replicas, low) if self.max_replicas is None else self.max_replicas
        return low, high

    @property
    def autoscaling(self) -> bool:
        low, high = self.bounds
        return low != high

    def deployment_options(self, settings: Settings, cpus: int) -> dict:
        """``serve.deployment`` options: replica count or autoscaling, the CPUs each replica
        reserves (its intra-op threads, or an equal share of `cpus` where those would not fit all of
        the most replicas), requests in flight per replica (the inference gate's capacity, so Ray never
        hands a replica more than it admits), requests Ray's proxy holds unassigned (as many as the most
        replicas' gates admit: every request waits there while the router picks a replica, so a smaller
        bound drops bursts the fleet has room for), Ray's 503 beyond that, and the drain time on shutdown."""
        low, high = self.bounds
        threads = replica_threads(settings, high, cpus)
        gate = settings.inference_concurrency + settings.max_queued
        options: dict = {
            "ray_actor_options": {"num_cpus": min(float(threads), cpus / high)},
            "max_ongoing_requests": gate,
            "max_queued_requests": gate * high,
            "backpressure_config": {"status_code": 503, "retry_after_s": settings.retry_after_s},
            "graceful_shutdown_timeout_s": settings.shutdown_timeout_s,
        }
        if self.autoscaling:
            options["autoscaling_config"] = {"min_replicas": low, "max_replicas": high,
                                             "initial_replicas": self.replicas,
                                             "target_ongoing_requests": self.target_ongoing_requests}
        else:
            options["num_replicas"] = self.replicas
        return options


def replica_threads(settings: Settings, max_replicas: int, cpus: int) -> int:
    """onnxruntime intra-op threads per session of a replica: `--threads`, else the replica's share
    of the physical cores, max(1, physical cores // max replicas) (never more than Ray's CPUs)."""
    if settings.threads is not None:
        return settings.threads
    physical = psutil.cpu_count(logical=False) or cpus
    return max(1, min(physical, cpus) // max_replicas)


class ReplicaHeaderMiddleware:
    """Add ``x-larpose-replica: <replica id>`` to every answer (pure ASGI, outermost).

    Ray's proxy gives every request an ``x-request-id`` (the client's, or a new uuid4) and appends
    it to the answer itself; the app adopted that same id, so its copy is dropped here and the
    answer carries the header once, as under uvicorn. An id the app refused (not 1-128 characters
    of [A-Za-z0-9._:-]) stays beside the proxy's copy: the app's is the one in the body.
    """

    def __init__(self, app: ASGIApp, replica: str):
        self.app = app
        self.replica = replica.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        proxy_id = next((v for k, v in scope.get("headers", ()) if k == REQUEST_ID_HEADER.encode()), None)

        async def send_with_replica(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [(k, v) for k, v in message.get("headers", [])
                           if not (k == REQUEST_ID_HEADER.encode() and v == proxy_id)]
                message["headers"] = [*headers, (REPLICA_HEADER.encode(), self.replica)]
            await send(message)

        await self.app(scope, receive, send_with_replica)


def fleet_not_ready() -> str | None:
    """Why the deployment is not ready (a replica not running yet, the app deploying), or None.

    Asks the Serve controller; called from a replica, where ``serve.status()`` reaches it."""
    from ray import serve

    status = serve.status().applications.get(APP_NAME)
    if status is None:
        return f"the Serve application {APP_NAME!r} is not deployed"
    replicas = {state: n for deployment in status.deployments.values()
                for state, n in deployment.replica_states.items() if n}
    running = replicas.get("RUNNING", 0)
    if status.status != "RUNNING" or running == 0 or running != sum(replicas.values()):
        states = ", ".join(f"{n} {state.lower()}" for state, n in sorted(replicas.items())) or "no replicas"
        return f"{running} of {sum(replicas.values())} replicas ready ({states}; application {status.status.lower()})"
    return None


async def _fleet_readiness() -> str | None:
    return await anyio.to_thread.run_sync(fleet_not_ready)


class LarposeReplica:
    """One replica: the service app over `settings`, tagged with this replica's id."""

    def __init__(self, settings: Settings):
        self.settings = settings

    def __serve_build_asgi_app__(self) -> ASGIApp:
        from ray import serve

        from service.app import create_app

        replica = serve.get_replica_context().replica_id.unique_id
        app = create_app(self.settings, fleet_readiness=_fleet_readiness)
        app.add_middleware(ReplicaHeaderMiddleware, replica=replica)
        log.info("replica %s: %d onnxruntime threads per session", replica, self.settings.intra_op_threads())
        return app


def _wait_for_signal() -> int:
    """Block until SIGINT or SIGTERM; returns the signal number."""
    received: list[int] = []
    done = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        received.append(signum)
        done.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    done.wait()
    return received[0]


def serve_ray(settings: Settings, plan: ReplicaPlan) -> int:
    """Deploy the app on Ray Serve and serve until SIGINT or SIGTERM; returns the exit status (0).

    With ``plan.address`` it joins that cluster and removes only its application on exit;
    otherwise it starts a local Ray instance (no dashboard) and shuts it down on exit.
    """
    import ray
    from ray import serve

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report sent from here
    # Ray gives its HTTP proxy 5 s to answer a readiness check, three times, then replaces it: on a
    # busy machine a starting proxy can need longer (seen on 2 shared cores), so allow PROXY_READY_S.
    os.environ.setdefault("RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S", str(PROXY_READY_S))
    local = plan.address is None
    if local:
        ray.init(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=True)
    else:
        ray.init(address=plan.address, logging_level=logging.WARNING, log_to_driver=True)
    try:
        cpus = max(1, math.floor(ray.cluster_resources().get("CPU", 1)))
        low, high = plan.bounds
        threads = replica_threads(settings, high, cpus)
        replica_settings = settings.model_copy(update={"threads": threads, "workers": 1})
        options = plan.deployment_options(settings, cpus)
        serve.start(http_options={"host": settings.host, "port": settings.port,
                                  "keep_alive_timeout_s": settings.keep_alive_timeout_s})
        deployment = serve.deployment(serve.ingress()(LarposeReplica), name="LarposeReplica", **options)
        serve.run(deployment.bind(replica_settings), name=APP_NAME, route_prefix="/", blocking=False)
        log.info("ready: %s replicas (%d-%d) of %d onnxruntime threads on http://%s:%d (Ray CPUs: %d)",
                 plan.replicas, low, high, threads, settings.host, settings.port, cpus)
        signum = _wait_for_signal()
        log.info("%s: removing the application", signal.Signals(signum).name)
    finally:
        if local:
            serve.shutdown()
        else:
            serve.delete(APP_NAME)
        ray.shutdown()
    return 0
