"""``POST /v1/benchmark``: time the pipeline in process, one benchmark at a time."""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Annotated

import anyio
import onnxruntime as ort
from fastapi import APIRouter, Query, Request

from service.benchmarking import BenchmarkCase, benchmark_case
from service.deps import BenchmarkAccess, RequestIdDep, SceneParam, ServiceDep, check_iterations
from service.imaging import decode_image
from service.problems import ProblemError, problem_responses
from service.schemas import BenchmarkCaseOut, BenchmarkResponse, MemoryOut, StageStatsOut
from service.telemetry import memory_usage
from service.uploads import IMAGE_BODY_OPENAPI, read_image_upload

router = APIRouter(prefix="/v1", tags=["benchmark"])
MAX_CASES = 8
DEFAULT_REPEATS = 20

_OPTIONAL_BODY = {"requestBody": {**IMAGE_BODY_OPENAPI["requestBody"], "required": False,
                                  "description": "optional image (as for /v1/localize); default: the bundle's first sample"}}


def _busy(retry_after_s: int) -> ProblemError:
    return ProblemError("benchmark_busy", "another benchmark is running; retry later",
                        headers={"Retry-After": str(retry_after_s)})


@router.post(
    "/benchmark",
    response_model=BenchmarkResponse,
    dependencies=[BenchmarkAccess],
    openapi_extra=_OPTIONAL_BODY,
    responses=problem_responses(
        "unauthorized", "benchmark_disabled", "cross_origin", "foreign_host", "payload_too_large", "unsupported_media_type", "validation_error",
        "invalid_image", "iterations_out_of_range", "unknown_scene", "benchmark_busy", "overloaded",
    ),
)
async def benchmark(
    request: Request,
    service: ServiceDep,
    request_id: RequestIdDep,
    scene: SceneParam,
    iterations: Annotated[
        list[int] | None,
        Query(description="iteration counts to time, one case each (repeat the parameter); default 0 and the default"),
    ] = None,
    repeats: Annotated[
        int | None,
        Query(ge=1, description=f"timed runs per case (default {DEFAULT_REPEATS}), at most LARPOSE_BENCHMARK_MAX_REPEATS"),
    ] = None,
    warmup: Annotated[int, Query(ge=0, le=100, description="untimed runs per case before timing")] = 3,
) -> BenchmarkResponse:
    """Warm up, then run the pipeline `repeats` times per iteration count; latency statistics per stage.

    Needs ``Authorization: Bearer <LARPOSE_BENCHMARK_TOKEN>`` when a token is set (and a token is
    required when the server listens beyond loopback); refuses cross-origin browser requests, and
    without a token a Host header other than loopback's. Shares the inference gate with /v1/localize.
    """
    settings, localizer = service.settings, service.localizer
    if repeats is None:
        repeats = min(DEFAULT_REPEATS, settings.benchmark_max_repeats)
    if repeats > settings.benchmark_max_repeats:
        raise ProblemError("validation_error", f"repeats must be at most {settings.benchmark_max_repeats}, got {repeats}")
    counts = sorted(set(iterations)) if iterations else sorted({0, service.default_iterations})
    if len(counts) > MAX_CASES:
        raise ProblemError("validation_error", f"at most {MAX_CASES} distinct iteration counts, got {len(counts)}")
    for count in counts:
        check_iterations(service, count)
    service.check_capacity()
    if service.benchmark_slot.value == 0:
        raise _busy(settings.retry_after_s)
    data = await read_image_upload(request, required=False)
    source = "upload"
    if data is None:
        if not localizer.manifest.samples:
            raise ProblemError("missing_image", "the bundle has no sample images: upload one")
        source = localizer.manifest.samples[0].file
        data = (localizer.bundle_dir / source).read_bytes()

    def work() -> tuple[float, list[BenchmarkCase]]:
        start = time.perf_counter()
        image = decode_image(data, settings.max_image_pixels, settings.max_aspect_ratio)
        decode_ms = (time.perf_counter() - start) * 1e3
        return decode_ms, [benchmark_case(localizer, image, n, repeats, warmup, scene) for n in counts]

    # The slot is taken only once the body is in: a slow upload cannot lock other benchmarks out.
    try:
        service.benchmark_slot.acquire_nowait()
    except anyio.WouldBlock:
        raise _busy(settings.retry_after_s) from None
    try:
        decode_ms, cases = await service.run_inference(work)
    finally:
        service.benchmark_slot.release()
    return BenchmarkResponse(
        request_id=request_id,
        bundle_id=localizer.manifest.bundle_id,
        image=source,
        decode_ms=decode_ms,
        scene=scene,
        threads=localizer.threads,
        workers=settings.workers,
        onnxruntime_version=ort.__version__,
        cases=[
            BenchmarkCaseOut(
                iterations=c.iterations, repeats=c.repeats, warmup=c.warmup, throughput_per_s=c.throughput_per_s,
                stages={name: StageStatsOut(**asdict(stats)) for name, stats in c.stages.items()},
            )
            for c in cases
        ],
        memory=MemoryOut.of(memory_usage(localizer.bundle_bytes)),
    )
