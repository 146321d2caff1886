"""HTTP load against a real ``larpose serve`` subprocess on loopback, with its memory sampled.

- ``ServerProcess``: ``python -m larpose.cli serve`` on 127.0.0.1 and a free port (never another
  interface), waited on until ``/v2/health/ready`` answers 200, stopped with SIGTERM (then SIGKILL).
- ``RssSampler``: the server's resident memory (its process and any children, psutil) every
  `interval_s` in a background thread, with named phases for the plot.
- ``paired_overhead``: HTTP at concurrency 1 against the in-process pipeline, alternating one
  request and one run, so that drifting background load cancels out of their difference; once per
  upload format (``Upload``: the PNG sample and its JPEG copy).
- ``run_level``: a closed-loop load generator on one ``httpx.AsyncClient``: `concurrency` workers
  each POST the image to ``/v1/localize`` and send the next request when the answer arrives, until
  `duration_s` has passed or `max_requests` were sent, whichever comes first. A 503 (the service's
  inference gate is full) is counted apart from other errors and its worker pauses `pause_after_503_s`
  before retrying, so rejected requests do not spin the shared cores. Latency is measured from
  sending to the whole answer received, on 200 answers only.
- ``load_test``: all of it against one server, then a soak: the highest concurrency for
  `soak_s` seconds, whose RSS samples tell whether the service's memory grows under steady load.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
import psutil
from tqdm import tqdm

from larpose.errors import LarposeError
from service.benchmarking import StageStats

LOOPBACK = "127.0.0.1"


def localize_params(iterations: int) -> dict[str, int | str]:
    """Query of every timed POST /v1/localize: the graphs alone (``match=false``), as the in-process
    Localizer the overhead is measured against (``bench.measure``) runs them."""
    return {"iterations": iterations, "match": "false"}


class ServerError(LarposeError):
    """The benchmarked server did not start or stopped early; the message ends with its log."""


def free_port() -> int:
    """A TCP port free on the loopback interface right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((LOOPBACK, 0))
        return sock.getsockname()[1]


def _require_loopback(base_url: str) -> None:
    host = urlsplit(base_url).hostname or ""
    if host != "localhost" and not ipaddress.ip_address(host).is_loopback:
        raise ValueError(f"load tests target loopback only, not {base_url}")


@dataclass(frozen=True)
class ServerSettings:
    """The flags the benchmark passes to ``larpose serve`` (all explicit, so the report states them)."""

    bundle_dir: Path
    threads: int
    workers: int
    inference_concurrency: int
    max_queued: int
    warmup_runs: int

    def argv(self, port: int) -> list[str]:
        return [sys.executable, "-m", "larpose.cli", "serve", "--bundle", str(self.bundle_dir), "--host", LOOPBACK,
                "--port", str(port), "--threads", str(self.threads), "--workers", str(self.workers),
                "--inference-concurrency", str(self.inference_concurrency), "--max-queued", str(self.max_queued),
                "--warmup-runs", str(self.warmup_runs), "--log-level", "warning"]


class ServerProcess:
    """A running ``larpose serve``; use as a context manager (see the module docstring)."""

    def __init__(self, settings: ServerSettings, log_path: Path, ready_timeout_s: float = 180.0):
        self.settings = settings
        self.port = free_port()
        self.base_url = f"http://{LOOPBACK}:{self.port}"
        self.log_path = log_path
        self.ready_timeout_s = ready_timeout_s
        self._proc: subprocess.Popen | None = None
        self.startup_s = float("nan")

    @property
    def pid(self) -> int:
        assert self._proc is not None
        return self._proc.pid

    def _log_tail(self, chars: int = 2000) -> str:
        return self.log_path.read_text(errors="replace")[-chars:] if self.log_path.exists() else ""

    def __enter__(self) -> ServerProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("LARPOSE_")}  # flags say everything
        start = time.perf_counter()
        with open(self.log_path, "wb") as log:
            self._proc = subprocess.Popen(self.settings.argv(self.port), stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            self._wait_ready()
        except BaseException:
            self.stop()
            raise
        self.startup_s = time.perf_counter() - start
        return self

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        with httpx.Client(base_url=self.base_url, timeout=2.0, trust_env=False) as client:
            while time.monotonic() < deadline:
                if self._proc.poll() is not None:
                    raise ServerError(f"larpose serve exited with code {self._proc.returncode}:\n{self._log_tail()}")
                try:
                    if client.get("/v2/health/ready").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
        raise ServerError(f"larpose serve was not ready after {self.ready_timeout_s:.0f} s:\n{self._log_tail()}")

    def stop(self) -> None:
        if self._proc is None or self._proc.poll() is not None:
            return
        self._proc.send_signal(signal.SIGTERM)
        try:
            self._proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(timeout=10)

    def __exit__(self, *exc_info) -> None:
        self.stop()


def process_rss_bytes(process: psutil.Process) -> int:
    """RSS of a process plus its children (uvicorn workers), bytes; 0 once it is gone."""
    try:
        total = process.memory_info().rss
        for child in process.children(recursive=True):
            try:
                total += child.memory_info().rss
            except psutil.NoSuchProcess:
                pass
        return total
    except psutil.NoSuchProcess:
        return 0


@dataclass
class RssSampler:
    """Samples `pid`'s RSS every `interval_s` seconds from a background thread while entered."""

    pid: int
    interval_s: float = 0.05
    samples: list[tuple[float, int]] = field(default_factory=list)
    """(seconds since the sampler started, RSS bytes)."""
    phases: list[tuple[str, float, float]] = field(default_factory=list)
    """(label, start s, end s) on the same clock."""

    def __post_init__(self) -> None:
        self._process = psutil.Process(self.pid)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="rss-sampler", daemon=True)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.samples.append((self.now(), process_rss_bytes(self._process)))
            self._stop.wait(self.interval_s)

    @contextmanager
    def phase(self, label: str) -> Iterator[None]:
        start = self.now()
        try:
            yield
        finally:
            self.phases.append((label, start, self.now()))

    def __enter__(self) -> RssSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc_info) -> None:
        self._stop.set()
        self._thread.join()
        self.samples.append((self.now(), process_rss_bytes(self._process)))

    def peak_bytes(self) -> int:
        return max(rss for _, rss in self.samples)


@dataclass(frozen=True)
class LevelResult:
    """One concurrency level. Latency statistics are of 200 answers; None when there were none."""

    concurrency: int
    elapsed_s: float
    requests: int
    ok: int
    overloaded_503: int
    other_errors: dict[str, int]
    """HTTP status (or "transport") -> count, other than 200 and 503."""
    throughput_per_s: float
    """200 answers per second of the level's wall time."""
    latency: StageStats | None
    """Client side: request sent to answer received, ms."""
    server_total: StageStats | None
    """The answers' own timing_ms.total_ms: decode through the last iteration, ms."""
    decode: StageStats | None
    outside_pipeline: StageStats | None
    """Per request, client latency minus the server's total_ms: HTTP, routing, parsing, JSON, thread
    hand-off and, above the inference concurrency, the wait for a slot."""
    server_peak_rss_bytes: int | None
    """Largest memory.peak_rss_bytes the answers reported (the server's own high-water mark)."""


def _stats(values: list[float]) -> StageStats | None:
    return StageStats.of(values) if values else None


async def run_level(base_url: str, body: bytes, content_type: str, iterations: int, concurrency: int,
                    duration_s: float, max_requests: int, pause_after_503_s: float = 0.01,
                    progress: bool = True) -> LevelResult:
    """Closed-loop load at `concurrency` (see the module docstring); one untimed request per worker first."""
    _require_loopback(base_url)
    if concurrency < 1 or max_requests < 1 or duration_s <= 0:
        raise ValueError("need concurrency >= 1, max_requests >= 1 and duration_s > 0")
    headers = {"content-type": content_type}
    params = localize_params(iterations)
    latency_ms: list[float] = []
    server_ms: list[float] = []
    decode_ms: list[float] = []
    outside_ms: list[float] = []
    peak_rss: list[int] = []
    statuses: Counter[str] = Counter()
    sent = 0
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=base_url, timeout=60.0, limits=limits, trust_env=False) as client:

        async def post() -> httpx.Response:
            return await client.post("/v1/localize", params=params, content=body, headers=headers)

        await asyncio.gather(*(post() for _ in range(concurrency)), return_exceptions=True)  # connect, warm
        bar = tqdm(total=max_requests, desc=f"http c={concurrency}", unit="req", leave=False, disable=not progress)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + duration_s

        async def worker() -> None:
            nonlocal sent
            while loop.time() < deadline and sent < max_requests:
                sent += 1
                t0 = time.perf_counter()
                try:
                    response = await post()
                except httpx.HTTPError:
                    statuses["transport"] += 1
                    continue
                finally:
                    bar.update(1)
                elapsed_ms = (time.perf_counter() - t0) * 1e3
                statuses[str(response.status_code)] += 1
                if response.status_code == 200:
                    answer = response.json()
                    timing = answer["timing_ms"]
                    latency_ms.append(elapsed_ms)
                    server_ms.append(timing["total_ms"])
                    decode_ms.append(timing["decode_ms"])
                    outside_ms.append(elapsed_ms - timing["total_ms"])
                    if answer["memory"]["peak_rss_bytes"] is not None:
                        peak_rss.append(answer["memory"]["peak_rss_bytes"])
                elif response.status_code == 503:
                    await asyncio.sleep(pause_after_503_s)

        start = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        elapsed_s = time.perf_counter() - start
        bar.close()
    ok = statuses.pop("200", 0)
    overloaded = statuses.pop("503", 0)
    return LevelResult(
        concurrency=concurrency, elapsed_s=elapsed_s, requests=sent, ok=ok, overloaded_503=overloaded,
        other_errors=dict(sorted(statuses.items())), throughput_per_s=ok / elapsed_s,
        latency=_stats(latency_ms), server_total=_stats(server_ms), decode=_stats(decode_ms),
        outside_pipeline=_stats(outside_ms), server_peak_rss_bytes=max(peak_rss) if peak_rss else None,
    )


@dataclass(frozen=True)
class PairedOverhead:
    """HTTP at concurrency 1 and the in-process pipeline, alternately, one request then one run."""

    repeats: int
    http: StageStats
    """Client side (a synchronous httpx client), ms."""
    in_process: StageStats
    """The benchmark process's own Localizer on the same image, total_ms."""
    server_total: StageStats
    decode: StageStats
    outside_pipeline: StageStats
    healthz: StageStats
    """GET /healthz round trips in the same pairs: the HTTP stack's floor (no body, no worker thread)."""
    overhead_p50_ms: float
    """http.p50 - in_process.p50."""


def paired_overhead(base_url: str, body: bytes, content_type: str, iterations: int,
                    in_process_ms: Callable[[], float], repeats: int, warmup: int,
                    progress: bool = True) -> PairedOverhead:
    """Alternate one HTTP request, one in-process run and one GET /healthz `repeats` times (after
    `warmup` rounds), so all see the same background load; the server is idle while the benchmark
    process computes."""
    _require_loopback(base_url)
    series: dict[str, list[float]] = {"http": [], "in_process": [], "server_total": [], "decode": [], "outside": [],
                                      "healthz": []}
    with httpx.Client(base_url=base_url, timeout=60.0, trust_env=False) as client:
        for r in tqdm(range(warmup + repeats), desc="http paired c=1", unit="pair", leave=False,
                      disable=not progress):
            t0 = time.perf_counter()
            response = client.post("/v1/localize", params=localize_params(iterations), content=body,
                                   headers={"content-type": content_type})
            http_ms = (time.perf_counter() - t0) * 1e3
            if response.status_code != 200:
                raise ServerError(f"POST /v1/localize answered {response.status_code}: {response.text[:500]}")
            local_ms = in_process_ms()
            t1 = time.perf_counter()
            client.get("/healthz").raise_for_status()
            healthz_ms = (time.perf_counter() - t1) * 1e3
            if r < warmup:
                continue
            series["healthz"].append(healthz_ms)
            timing = response.json()["timing_ms"]
            series["http"].append(http_ms)
            series["in_process"].append(local_ms)
            series["server_total"].append(timing["total_ms"])
            series["decode"].append(timing["decode_ms"])
            series["outside"].append(http_ms - timing["total_ms"])
    stats = {k: StageStats.of(v) for k, v in series.items()}
    return PairedOverhead(repeats, stats["http"], stats["in_process"], stats["server_total"], stats["decode"],
                          stats["outside"], stats["healthz"], stats["http"].p50_ms - stats["in_process"].p50_ms)


@dataclass(frozen=True)
class Upload:
    """One image body for the paired overhead, and the in-process run on the same image decoded."""

    name: str
    body: bytes
    media_type: str
    in_process_ms: Callable[[], float]
    """Runs the benchmark process's pipeline once on the decoded image; returns its total ms."""


@dataclass(frozen=True)
class LoadTest:
    server: ServerSettings
    startup_s: float
    """From spawning ``larpose serve`` to its first 200 on /v2/health/ready (imports, load, warm-up)."""
    ready_rss_bytes: int
    """The server's RSS once ready, before any load."""
    sampled_peak_rss_bytes: int
    """The largest RSS sampled from start-up to the end of the load."""
    reported_peak_rss_bytes: int | None
    """The server's own lifetime high-water mark (getrusage, in its answers), start-up included."""
    peak_rss_bytes: int
    """The larger of the two."""
    paired: dict[str, PairedOverhead]
    """By upload name (Upload.name)."""
    levels: list[LevelResult]
    soak: LevelResult
    """The highest concurrency held for soak_s seconds, after the levels."""
    rss_samples: list[tuple[float, int]]
    phases: list[tuple[str, float, float]]


def load_test(server: ServerSettings, body: bytes, content_type: str, iterations: int, concurrencies: list[int],
              duration_s: float, max_requests: int, work_dir: Path, uploads: list[Upload],
              paired_repeats: int, soak_s: float, rss_interval_s: float = 0.05, idle_s: float = 1.0,
              progress: bool = True) -> LoadTest:
    """Start the server; sample its RSS while idle for `idle_s`; measure the paired overhead of each
    upload; run every concurrency level in turn with `body`; then the soak (module docstring)."""
    quiet = logging.getLogger("httpx")  # logs every request at INFO
    level_before = quiet.level
    quiet.setLevel(logging.WARNING)
    try:
        with ServerProcess(server, work_dir / "serve.log") as proc, RssSampler(proc.pid, rss_interval_s) as rss:
            ready_rss = process_rss_bytes(psutil.Process(proc.pid))
            with rss.phase("idle"):
                time.sleep(idle_s)
            paired = {}
            for upload in uploads:
                with rss.phase(f"paired {upload.name}"):
                    paired[upload.name] = paired_overhead(
                        proc.base_url, upload.body, upload.media_type, iterations, upload.in_process_ms,
                        paired_repeats, warmup=max(1, paired_repeats // 10), progress=progress)
            levels = []
            for concurrency in concurrencies:
                with rss.phase(f"c={concurrency}"):
                    levels.append(asyncio.run(run_level(proc.base_url, body, content_type, iterations, concurrency,
                                                        duration_s, max_requests, progress=progress)))
            with rss.phase("soak"):
                soak = asyncio.run(run_level(proc.base_url, body, content_type, iterations, max(concurrencies),
                                             soak_s, max(1, int(soak_s * 1000)), progress=progress))
            startup_s = proc.startup_s
    finally:
        quiet.setLevel(level_before)
    reported = max((lv.server_peak_rss_bytes for lv in [*levels, soak] if lv.server_peak_rss_bytes is not None),
                   default=None)
    sampled = rss.peak_bytes()
    return LoadTest(server, startup_s, ready_rss, sampled, reported, max(sampled, reported or 0), paired, levels,
                    soak, rss.samples, rss.phases)


def rss_growth_bytes(samples: list[tuple[float, int]], start_s: float, end_s: float, part: float = 0.2) -> int:
    """How much RSS rose over [start_s, end_s]: median of the last `part` of its samples minus the
    median of the first `part` (medians, so a single spike does not count as growth)."""
    inside = [rss for t, rss in samples if start_s <= t <= end_s]
    if len(inside) < 2:
        raise ValueError(f"only {len(inside)} RSS samples between {start_s:.1f} s and {end_s:.1f} s")
    k = max(1, int(len(inside) * part))
    return int(np.median(inside[-k:]) - np.median(inside[:k]))
