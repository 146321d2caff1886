"""Response schemas of the HTTP API; their Field descriptions are the API manual (OpenAPI).

Frames and units: a pose is camera-to-world. ``position_m`` is the camera centre in the scene's
world frame, in metres; ``quaternion_wxyz`` is the rotation from camera axes to world axes, unit,
w first, w >= 0. Durations are milliseconds (``*_ms``), memory is bytes.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from larpose.bundle import BundleManifest
from larpose.matching import MatchConfig, MatchRefusal, MatchResult
from service.pipeline import ConvergenceRule, LocalizationResult, Pose, RefineStep
from service.telemetry import MemoryUsage


class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PoseOut(_Out):
    position_m: list[float] = Field(
        min_length=3, max_length=3, description="camera centre (x, y, z) in the scene's world frame, metres"
    )
    quaternion_wxyz: list[float] = Field(
        min_length=4, max_length=4,
        description="camera-to-world rotation as a unit quaternion (w, x, y, z), w >= 0",
    )
    frame: Literal["camera_to_world"] = Field(
        default="camera_to_world", description="the pose maps camera coordinates to world coordinates"
    )

    @classmethod
    def of(cls, pose: Pose) -> PoseOut:
        return cls(position_m=list(pose.position_m), quaternion_wxyz=list(pose.quaternion_wxyz))


class RelativePoseOut(_Out):
    translation_m: list[float] = Field(
        min_length=3, max_length=3,
        description="t_rel = t_input - t_query, world frame, metres (the refiner's raw prediction)",
    )
    quaternion_wxyz: list[float] = Field(
        min_length=4, max_length=4, description="R_rel = R_query^T R_input, w first, raw (not normalised)"
    )


class SceneOut(_Out):
    name: str = Field(description="scene name")
    id: int = Field(ge=0, description="scene index in the bundle's scene list")
    confidence: float = Field(ge=0, le=1, description="the APR's probability of this scene, exp(log p)")
    source: Literal["classified", "requested"] = Field(
        description="'classified': the APR's most likely scene; 'requested': given by the `scene` parameter"
    )


class ConvergenceOut(_Out):
    """How much the last refinement iteration still moved the pose: small steps mean the refiner settled."""

    last_step_m: float | None = Field(
        description="distance the last iteration moved the camera centre, metres; null when iterations = 0"
    )
    last_step_deg: float | None = Field(
        description="angle the last iteration turned the camera, degrees; null when iterations = 0"
    )
    converged: bool | None = Field(
        description="last_step_m <= max_step_m and last_step_deg <= max_step_deg; null when iterations = 0"
    )
    max_step_m: float = Field(description="the server's threshold for converged, metres")
    max_step_deg: float = Field(description="the server's threshold for converged, degrees")

    @classmethod
    def of(cls, result: LocalizationResult, rule: ConvergenceRule) -> ConvergenceOut:
        return cls(last_step_m=result.last_step_m, last_step_deg=result.last_step_deg, converged=result.converged,
                   max_step_m=rule.max_step_m, max_step_deg=rule.max_step_deg)


class TraceStepOut(_Out):
    iteration: int = Field(ge=1, description="refinement iteration, from 1")
    pose: PoseOut = Field(description="pose after this iteration")
    rel_pose: RelativePoseOut = Field(description="relative pose from the query camera to this iteration's input pose")

    @classmethod
    def of(cls, iteration: int, step: RefineStep) -> TraceStepOut:
        rel = step.rel_pose
        return cls(
            iteration=iteration,
            pose=PoseOut.of(step.pose),
            rel_pose=RelativePoseOut(translation_m=list(rel.position_m), quaternion_wxyz=list(rel.quaternion_wxyz)),
        )


class MatchOut(_Out):
    """Refinement by matching against the bundle's reference views (larpose.matching)."""

    accepted: bool = Field(description="whether the PnP pose was taken as `pose` (enough inliers, near the estimate)")
    correspondences: int = Field(ge=0, description="2D-3D matches that passed the ratio test")
    inliers: int = Field(ge=0, description="RANSAC inliers of the PnP pose")
    views: list[int] = Field(description="ids of the keyframes matched, nearest to the refined pose first")
    reason: MatchRefusal | None = Field(
        description="why the pose was not taken, null when accepted: the image's aspect ratio is not the "
        "references'; too few ratio-test matches; too few RANSAC inliers; the PnP pose lies more than "
        f"{MatchConfig().max_shift_m:g} m from the refined estimate (most often a match to repeated structure)")

    @classmethod
    def of(cls, match: MatchResult) -> MatchOut:
        return cls(accepted=match.accepted, correspondences=match.correspondences, inliers=match.inliers,
                   views=list(match.views), reason=match.reason)


class TimingOut(_Out):
    decode_ms: float = Field(ge=0, description="image decoding (Pillow), ms")
    preprocess_ms: float = Field(ge=0, description="resize, crop, normalise, ms")
    apr_ms: float = Field(ge=0, description="the APR graph (scene, initial pose, latents), ms")
    image_encode_ms: float | None = Field(
        description="the separate image encoder ('paper' bundles, when refining), ms; null otherwise"
    )
    refine_ms: list[float] = Field(description="one refine_step graph run per iteration, ms")
    detect_ms: float | None = Field(
        description="SIFT detection of the query for matching, ms: it runs beside preprocessing and the graphs, so "
                    "only what outlasts them is on the request's path (inside match_ms); null when not run")
    match_ms: float | None = Field(
        description="from the end of the graphs to the end of matching and PnP (any wait for detection included), "
                    "ms; null when not run")
    total_ms: float = Field(ge=0, description="decode through the last iteration, ms (excludes HTTP I/O)")


class MemoryOut(_Out):
    rss_bytes: int = Field(description="resident memory of this worker process after the request, bytes")
    peak_rss_bytes: int | None = Field(description="peak resident memory of this worker process so far, bytes")
    bundle_bytes: int = Field(description="size of the bundle's files on disk, bytes")

    @classmethod
    def of(cls, usage: MemoryUsage) -> MemoryOut:
        return cls(rss_bytes=usage.rss_bytes, peak_rss_bytes=usage.peak_rss_bytes, bundle_bytes=usage.bundle_bytes)


class LocalizeResponse(_Out):
    request_id: str = Field(description="the X-Request-ID sent, or a generated one")
    bundle_id: str = Field(description="id of the model bundle that answered")
    iterations: int = Field(ge=0, description="refinement iterations run")
    pose: PoseOut = Field(description="final pose: the PnP pose when `match` was accepted, else the start pose "
                          "(see `start`) refined `iterations` times")
    apr_pose: PoseOut = Field(description="the APR's estimate for the scene used (whatever the start)")
    start: Literal["apr", "prior"] = Field(
        description="where the refinement started: 'apr' (the APR's estimate) or 'prior' (the `prior_pose` sent)"
    )
    scene: SceneOut
    convergence: ConvergenceOut
    trace: list[TraceStepOut] | None = Field(description="every iteration, when `trace=true`; else null")
    match: MatchOut | None = Field(description="matching against the reference views; null when it did not run")
    timing_ms: TimingOut
    memory: MemoryOut

    @classmethod
    def of(
        cls, result: LocalizationResult, request_id: str, bundle_id: str, decode_ms: float, memory: MemoryUsage,
        trace: bool, rule: ConvergenceRule,
    ) -> LocalizeResponse:
        t = result.timings
        return cls(
            request_id=request_id,
            bundle_id=bundle_id,
            iterations=result.iterations,
            pose=PoseOut.of(result.pose),
            apr_pose=PoseOut.of(result.apr_pose),
            start=result.start,
            scene=SceneOut(name=result.scene_name, id=result.scene_id, confidence=min(1.0, result.scene_confidence),
                           source=result.scene_source),
            convergence=ConvergenceOut.of(result, rule),
            trace=[TraceStepOut.of(i + 1, s) for i, s in enumerate(result.trace or [])] if trace else None,
            match=None if result.match is None else MatchOut.of(result.match),
            timing_ms=TimingOut(decode_ms=decode_ms, preprocess_ms=t.preprocess_ms, apr_ms=t.apr_ms,
                                image_encode_ms=t.image_encode_ms, refine_ms=list(t.refine_ms),
                                detect_ms=t.detect_ms, match_ms=t.match_ms, total_ms=decode_ms + t.total_ms),
            memory=MemoryOut.of(memory),
        )


class StageStatsOut(_Out):
    """Statistics of one stage over the timed runs; percentiles by linear interpolation."""

    count: int = Field(description="timed runs")
    mean_ms: float
    std_ms: float = Field(description="population standard deviation, ms")
    min_ms: float
    p50_ms: float
    p90_ms: float
    p95_ms: float
    p99_ms: float
    max_ms: float


class BenchmarkCaseOut(_Out):
    iterations: int = Field(ge=0, description="refinement iterations per run")
    repeats: int = Field(ge=1, description="timed runs (after the warm-up)")
    warmup: int = Field(ge=0, description="untimed runs before")
    stages: dict[str, StageStatsOut] = Field(
        description="per stage: preprocess, apr, image_encode ('paper' only), refine (sum of the iterations), "
        "refine_step (each iteration), total (preprocess through the last iteration)"
    )
    throughput_per_s: float = Field(description="runs per second, one after another: repeats / sum of totals")


class BenchmarkResponse(_Out):
    request_id: str
    bundle_id: str
    image: str = Field(description="'upload' or the bundle sample file used")
    decode_ms: float = Field(description="decoding the image once, ms (not part of the runs)")
    scene: str | None = Field(description="scene forced with `scene`, or null (classified each run)")
    threads: int = Field(description="onnxruntime intra-op threads per session")
    workers: int = Field(description="uvicorn worker processes configured")
    onnxruntime_version: str
    cases: list[BenchmarkCaseOut]
    memory: MemoryOut


class SampleOut(_Out):
    file: str = Field(description="image path relative to the bundle, e.g. 'samples/aisle-000.png'")
    scene: str = Field(description="scene name, one of scenes")
    t: tuple[float, float, float] | None = Field(
        default=None, description="ground-truth camera centre, world frame, metres; null unless details are shown"
    )
    q: tuple[float, float, float, float] | None = Field(
        default=None, description="ground-truth camera-to-world rotation, w first; null unless details are shown"
    )


class ModelOut(BundleManifest):
    """The served bundle's manifest as ``GET /v1/model`` shows it: never a path of the machine that
    built it; package versions and the samples' ground truth only with details."""

    versions: dict[str, str] = Field(description="package versions used for training and export; {} unless details")
    samples: list[SampleOut] = Field(default_factory=list, description="sample test images")
