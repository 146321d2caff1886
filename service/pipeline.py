"""The torch-free inference pipeline: a bundle's ONNX graphs under onnxruntime.

Per request (the bundle contract): preprocess -> ``apr`` -> scene = argmax(scene_logp) or the
requested one -> start pose = pose_all[scene], or the caller's prior pose; image latents =
latent_*_all[scene] ("shared") or ``image_encoder`` outputs[scene] ("paper", run once per
request, only when refining) ->
N times ``refine_step(latents, pose, scene)`` -> final pose. The image is encoded once; each
iteration runs only the small refine graph. A bundle with ``refine_unrolled`` (K steps in one graph)
runs K of the N steps per call of it while at least K remain, the rest through refine_step: the
fixed per-call cost of onnxruntime is paid once per K steps. Every step's pose is returned either way;
the steps of one call share its time evenly in ``StageTimings.refine_ms``. The size of the last step (how far it moved the
pose) is reported with a ``converged`` flag by a ``ConvergenceRule``.

A bundle with reference views (``larpose.matching``) then matches each image against the keyframes
nearest to the refined pose and, when PnP finds enough inliers, answers that pose instead
(``match``; requests may turn it off). The query's SIFT detection needs no pose, so it runs in a
worker thread from the start of the request, beside preprocessing and the graphs (OpenCV and
onnxruntime both release the GIL); only matching and PnP wait for the refined pose.

One session per graph, created once, after any worker fork, with ``larpose.sessions``' options
(intra-op threads = the caller's count; Settings: physical cores // workers - 1, at least 1).
The batch dimension is dynamic (a batch of B images runs each graph once with B rows); the
image size is static (crop_size square).

``InferenceSession.run`` is thread-safe and releases the GIL; a Localizer keeps no per-request
state, so one instance serves concurrent threads.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
from PIL import Image

from larpose.bundle import MEMORY, REFINE_UNROLLED, BundleManifest, GraphSpec, graph_io, load_manifest
from larpose.errors import BundleError
from larpose.matching import Matcher, MatchResult, QueryFeatures, load_reference_views
from larpose.pose import normalize_pose, orientation_error_deg, position_error_m
from larpose.preprocess import preprocess_image
from larpose.sessions import cpu_session

_ORT_DTYPES = {"float32": "tensor(float)", "int64": "tensor(int64)"}


@dataclass(frozen=True)
class Pose:
    """position_m: (3,) camera centre, world frame, metres. quaternion_wxyz: (4,) camera-to-world."""

    position_m: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]

    @classmethod
    def from_vector(cls, pose_7: np.ndarray) -> Pose:
        values = [float(v) for v in pose_7]
        return cls(tuple(values[:3]), tuple(values[3:]))


@dataclass(frozen=True)
class RefineStep:
    """One refinement iteration: the pose it produced and the raw relative pose it predicted."""

    pose: Pose
    rel_pose: Pose
    """From the query camera to the input pose: t_rel (world frame, m), q_rel (w first, raw)."""


@dataclass
class StageTimings:
    """Wall-clock milliseconds per stage of one request; decode is measured by the caller."""

    preprocess_ms: float = 0.0
    apr_ms: float = 0.0
    image_encode_ms: float | None = None
    """Only in "paper" mode, and only when at least one iteration runs."""
    refine_ms: list[float] = field(default_factory=list)
    """One entry per iteration; iterations run in one refine_unrolled call share its time evenly."""
    detect_ms: float | None = None
    """SIFT detection of the batch's queries, its own duration: it runs beside preprocessing and the
    graphs, so only what outlasts them is on the request's path (inside `match_ms`); None when not run."""
    match_ms: float | None = None
    """From the end of the graphs to the end of matching and PnP (any wait for detection included),
    for the whole batch; None when not run."""
    total_ms: float = 0.0
    """From the start of preprocessing to the end of the last stage."""


@dataclass(frozen=True)
class ConvergenceRule:
    """A refinement counts as converged when its last step moved the pose by at most both limits."""

    max_step_m: float = 0.05
    max_step_deg: float = 1.0

    def converged(self, last_step_m: float, last_step_deg: float) -> bool:
        return last_step_m <= self.max_step_m and last_step_deg <= self.max_step_deg


@dataclass
class LocalizationResult:
    pose: Pose
    """Final pose: the PnP pose when matching succeeded, else the start pose after `iterations`
    refinement steps (the start itself when 0)."""
    apr_pose: Pose
    start: str
    """'apr' (refinement started from the APR pose) or 'prior' (from the caller's prior pose)."""
    scene_id: int
    scene_name: str
    scene_confidence: float
    """exp(scene_logp[scene_id]): the APR's probability of the scene used."""
    scene_source: str
    """'classified' (argmax of the APR) or 'requested' (given by the caller)."""
    iterations: int
    last_step_m: float | None
    """How far the last iteration moved the camera centre, metres; None when iterations == 0."""
    last_step_deg: float | None
    """How far the last iteration turned the camera, degrees; None when iterations == 0."""
    converged: bool | None
    """`ConvergenceRule` of the Localizer applied to the last step; None when iterations == 0."""
    trace: list[RefineStep] | None
    timings: StageTimings
    """Of the whole pass; a batch's results share it."""
    match: MatchResult | None = None
    """Matching against the reference views, when it ran (its pose is `pose` when not None)."""


def _check_signature(path: Path, name: str, spec: GraphSpec, session: ort.InferenceSession,
                     io: dict[str, tuple[tuple[str, ...], tuple[str, ...]]]) -> None:
    """The session's inputs and outputs must be the contract's and match the manifest's specs."""
    want_in, want_out = io[name]
    have_in = tuple(i.name for i in session.get_inputs())
    have_out = tuple(o.name for o in session.get_outputs())
    if set(have_in) != set(want_in) or set(have_out) != set(want_out):
        raise BundleError(path, f"graph has inputs {have_in} and outputs {have_out}; the contract needs "
                                f"inputs {want_in} and outputs {want_out}")
    declared = {t.name: t for t in spec.inputs + spec.outputs}
    for arg in list(session.get_inputs()) + list(session.get_outputs()):
        if arg.name not in declared:
            continue
        tensor = declared[arg.name]
        static = [d if isinstance(d, int) else None for d in tensor.shape]
        actual = [d if isinstance(d, int) else None for d in arg.shape]
        if _ORT_DTYPES[tensor.dtype] != arg.type or static != actual:
            raise BundleError(path, f"tensor {arg.name!r} is {arg.type} {arg.shape} in the graph but "
                                    f"{tensor.dtype} {tensor.shape} in the manifest")


def _as_pil(image: Image.Image | np.ndarray) -> Image.Image:
    """A decoded PIL image: one opened lazily is loaded here, before the detection thread and
    preprocessing read it at once (Pillow's lazy load is not thread-safe)."""
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"an image array must be uint8 (H, W, 3), got {image.dtype} {image.shape}")
        return Image.fromarray(image)
    image.load()
    return image


class Localizer:
    """A bundle's graphs loaded into onnxruntime sessions; `localize_batch` runs B images at once."""

    def __init__(self, bundle_dir: str | Path, manifest: BundleManifest, threads: int,
                 convergence: ConvergenceRule = ConvergenceRule(), use_unrolled: bool = True,
                 use_references: bool = True):
        self.bundle_dir = Path(bundle_dir)
        self.use_unrolled = use_unrolled
        """Whether refinement uses the bundle's refine_unrolled graph (when it has one); False runs
        every step through refine_step (what the benchmark compares it with)."""
        self.manifest = manifest
        self._io = graph_io(manifest.visual_encoder)
        self.threads = threads
        self.convergence = convergence
        self.bundle_bytes = sum((self.bundle_dir / f).stat().st_size for f in manifest.files())
        references = (load_reference_views(self.bundle_dir, manifest.reference_views, manifest.scenes)
                      if use_references else None)
        self.matcher = None if references is None else Matcher(references)
        """Refinement by matching, when the bundle has reference views and `use_references` (False: the
        graphs alone, what the benchmark compares with eager torch)."""
        self._detector = None if self.matcher is None else ThreadPoolExecutor(
            max_workers=os.cpu_count() or 1, thread_name_prefix="larpose-detect")
        """Runs ``Matcher.features`` beside the graphs (threads start on first use)."""
        self._sessions: dict[str, ort.InferenceSession] = {}
        for name, spec in manifest.graphs.items():
            if name == REFINE_UNROLLED and not use_unrolled:
                continue
            path = self.bundle_dir / spec.file
            try:
                session = cpu_session(path, threads)
            except Exception as exc:  # onnxruntime raises several private exception types
                raise BundleError(path, f"onnxruntime cannot load the graph: {exc}") from None
            _check_signature(path, name, spec, session, self._io)
            self._sessions[name] = session

    @classmethod
    def from_bundle(cls, bundle_dir: str | Path, threads: int, verify: bool = True,
                    convergence: ConvergenceRule = ConvergenceRule(), use_references: bool = True) -> Localizer:
        """Validate the bundle (checksums too, with `verify`) and create its sessions."""
        return cls(bundle_dir, load_manifest(bundle_dir, verify=verify), threads, convergence,
                   use_references=use_references)

    @property
    def scenes(self) -> list[str]:
        return self.manifest.scenes

    def localize(
        self,
        image: Image.Image | np.ndarray,
        iterations: int,
        scene: str | None = None,
        prior_pose: np.ndarray | None = None,
        trace: bool = False,
        match: bool | None = None,
    ) -> LocalizationResult:
        """Pose of the camera that took `image`: ``localize_batch`` of one image."""
        priors = None if prior_pose is None else np.asarray(prior_pose)[None]
        return self.localize_batch([image], iterations, scene=scene, prior_poses=priors, trace=trace,
                                   match=match)[0]

    def localize_batch(
        self,
        images: Sequence[Image.Image | np.ndarray],
        iterations: int,
        scene: str | None = None,
        prior_poses: np.ndarray | None = None,
        trace: bool = False,
        match: bool | None = None,
    ) -> list[LocalizationResult]:
        """Poses of the cameras that took `images` (8-bit RGB, PIL or uint8 (H, W, 3) arrays), in one
        batched pass through each graph.

        `iterations`: refinement steps, 0 <= iterations <= manifest.max_iterations.
        `scene`: a scene name for every image instead of the APR's classification (ValueError if unknown).
        `prior_poses`: (B, 7) camera-to-world poses [t (m, world frame), q (w first)] to refine from
        instead of the APR's estimates; quaternions are normalised (ValueError if non-finite or zero).
        `trace`: keep every iteration's pose and relative pose.
        `match`: refine by matching against the reference views; None = when the bundle has them
        (ValueError when True and it has none).
        """
        if match and self.matcher is None:
            raise ValueError("the bundle has no reference views to match against")
        if not 0 <= iterations <= self.manifest.max_iterations:
            raise ValueError(f"iterations must be in [0, {self.manifest.max_iterations}], got {iterations}")
        if not images:
            raise ValueError("no images to localize")
        batch = len(images)
        if prior_poses is not None:
            if np.shape(prior_poses) != (batch, 7):
                raise ValueError(f"prior_poses must have shape ({batch}, 7), got {np.shape(prior_poses)}")
            prior_poses = normalize_pose(prior_poses).astype(np.float32)
        requested_id = None if scene is None else self.manifest.scene_id(scene)
        pil_images = [_as_pil(image) for image in images]
        timings = StageTimings()
        start = time.perf_counter()
        detection = (self._detector.submit(self._detect, pil_images)
                     if self.matcher is not None and match is not False else None)

        x_b3hw = np.stack([preprocess_image(image, self.manifest.preprocess) for image in pil_images])
        after_pre = time.perf_counter()
        timings.preprocess_ms = (after_pre - start) * 1e3

        scene_logp, pose_all, latent_x_all, latent_q_all, *memory = self._sessions["apr"].run(
            list(self._io["apr"][1]), {"image": x_b3hw}
        )
        after_apr = time.perf_counter()
        timings.apr_ms = (after_apr - after_pre) * 1e3

        rows = np.arange(batch)
        scene_ids = np.argmax(scene_logp, axis=1) if requested_id is None else np.full(batch, requested_id)
        scene_ids = scene_ids.astype(np.int64)
        apr_b7 = np.ascontiguousarray(pose_all[rows, scene_ids], dtype=np.float32)
        pose_b7 = apr_b7 if prior_poses is None else prior_poses
        steps: list[list[RefineStep]] = [[] for _ in rows]
        last_step_m = last_step_deg = None
        if iterations > 0:
            if self.manifest.visual_encoder == "paper":
                latent_x_all, latent_q_all = self._sessions["image_encoder"].run(
                    list(self._io["image_encoder"][1]), {"image": x_b3hw}
                )
                timings.image_encode_ms = (time.perf_counter() - after_apr) * 1e3
            feeds = {
                "latent_x": np.ascontiguousarray(latent_x_all[rows, scene_ids]),
                "latent_q": np.ascontiguousarray(latent_q_all[rows, scene_ids]),
                "scene": scene_ids,
            } | ({MEMORY: memory[0]} if memory else {})
            done = 0
            while done < iterations:
                step_start = time.perf_counter()
                poses, rels, input_b7 = self._refine_call(feeds, pose_b7, iterations - done)
                pose_b7 = poses[-1]
                elapsed_ms = (time.perf_counter() - step_start) * 1e3
                timings.refine_ms.extend([elapsed_ms / len(poses)] * len(poses))
                if trace:
                    for i in rows:
                        steps[i].extend(RefineStep(Pose.from_vector(p[i]), Pose.from_vector(r[i]))
                                        for p, r in zip(poses, rels))
                done += len(poses)
            last_step_m = position_error_m(pose_b7[:, :3], input_b7[:, :3])
            last_step_deg = orientation_error_deg(pose_b7[:, 3:], input_b7[:, 3:])
        matches: list[MatchResult | None] = [None] * batch
        if detection is not None:
            match_start = time.perf_counter()
            queries, timings.detect_ms = detection.result()
            pose_b7 = pose_b7.copy()
            for i in rows:
                matches[i] = self.matcher.refine_features(queries[i], int(scene_ids[i]), pose_b7[i])
                if matches[i].accepted:
                    pose_b7[i] = matches[i].pose
            timings.match_ms = (time.perf_counter() - match_start) * 1e3
        timings.total_ms = (time.perf_counter() - start) * 1e3
        results = []
        for i in rows:
            sid = int(scene_ids[i])
            step_m = None if last_step_m is None else float(last_step_m[i])
            step_deg = None if last_step_deg is None else float(last_step_deg[i])
            results.append(LocalizationResult(
                pose=Pose.from_vector(pose_b7[i]),
                apr_pose=Pose.from_vector(apr_b7[i]),
                start="apr" if prior_poses is None else "prior",
                scene_id=sid,
                scene_name=self.manifest.scenes[sid],
                scene_confidence=math.exp(float(scene_logp[i, sid])),
                scene_source="classified" if requested_id is None else "requested",
                iterations=iterations,
                last_step_m=step_m,
                last_step_deg=step_deg,
                converged=None if step_m is None else self.convergence.converged(step_m, step_deg),
                trace=steps[i] if trace else None,
                timings=timings,
                match=matches[i],
            ))
        return results

    def _detect(self, images: list[Image.Image]) -> tuple[list[QueryFeatures | None], float]:
        """(``Matcher.features`` of each image, the milliseconds they took)."""
        start = time.perf_counter()
        queries = [self.matcher.features(image) for image in images]
        return queries, (time.perf_counter() - start) * 1e3

    def _refine_call(self, feeds: dict[str, np.ndarray], pose_b7: np.ndarray, remaining: int
                     ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
        """One refine graph call from `pose_b7`: refine_unrolled when at least its N steps remain,
        else refine_step. Returns each step's pose and raw relative pose (B, 7), and the last
        step's input pose."""
        steps = self.manifest.unrolled_iterations
        if self.use_unrolled and steps is not None and remaining >= steps:
            poses_bn7, rels_bn7 = self._sessions[REFINE_UNROLLED].run(
                list(self._io[REFINE_UNROLLED][1]), {**feeds, "pose": pose_b7})
            poses = [np.ascontiguousarray(poses_bn7[:, k]) for k in range(steps)]
            return poses, [rels_bn7[:, k] for k in range(steps)], poses[-2]
        refined_b7, rel_b7 = self._sessions["refine_step"].run(list(self._io["refine_step"][1]),
                                                               {**feeds, "pose": pose_b7})
        return [refined_b7], [rel_b7], pose_b7

    def warm_up(self, runs: int, iterations: int) -> None:
        """Run the whole pipeline `runs` times on a mid-grey image (first-run allocations, caches),
        with `iterations` steps and, when it is used, the unrolled graph's step count too."""
        size = self.manifest.preprocess.resize_shorter
        image = Image.new("RGB", (size, size), (128, 128, 128))
        counts = {iterations}
        if self.use_unrolled and self.manifest.unrolled_iterations is not None:
            counts.add(self.manifest.unrolled_iterations)
        for _ in range(runs):
            for count in sorted(counts):
                self.localize(image, iterations=count)
