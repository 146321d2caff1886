"""Refinement by matching: the query's SIFT keypoints against stored training views with depth,
then PnP + RANSAC (OpenCV), the structure-based step of hierarchical localization (hloc).

A bundle's ``reference_views.npz`` holds, per scene, keyframes of the training walks: each one's
pose and its SIFT keypoints lifted to world points by the frame's depth (stored compactly: the
descriptors as uint8 codes of their leading principal components, ``DescriptorCode``; the points as
int16 millimetres from their keyframe's camera). For a
query, the keyframes nearest to the current estimate (metres + degrees / ``deg_per_m``) are
matched (Lowe's ratio test); their 2D-3D correspondences go through ``cv2.solvePnPRansac`` (USAC,
with local optimisation) and a Levenberg-Marquardt refit on the inliers. The PnP pose replaces the
estimate only with at least ``min_inliers`` inliers and within ``max_shift_m`` of it; otherwise the
estimate stands and the result says why. Torch-free.
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal, get_args

import cv2
import numpy as np
from PIL import Image
from tqdm import tqdm

from larpose.bundle import FileSpec, file_spec, load_manifest, write_manifest
from larpose.data.index import load_split
from larpose.data.intrinsics import Intrinsics
from larpose.data.subsets import sample_subset
from larpose.errors import BundleError
from larpose.fsio import atomic_write_bytes
from larpose.pose import orientation_error_deg, position_error_m, quat_to_rotmat, rotmat_to_quat

REFERENCE_VIEWS_NAME = "reference_views.npz"
DESCRIPTOR_BYTES = 128
POINT_UNIT_M = 1e-3
"""Stored points are int16 multiples of this from their keyframe's camera centre (so within 32.7 m)."""
MatchRefusal = Literal["other_aspect_ratio", "too_few_correspondences", "too_few_inliers", "far_from_estimate"]
"""Why a PnP pose was not taken: the image's aspect ratio is not the references'; fewer ratio-test
matches than `min_inliers`; fewer RANSAC inliers; the pose lies over `max_shift_m` from the estimate."""
MATCH_REFUSALS: tuple[str, ...] = get_args(MatchRefusal)


@dataclass(frozen=True)
class KeyframeConfig:
    """How the reference views are chosen and described.

    A training frame becomes a keyframe unless an earlier keyframe of its scene lies within
    `spacing_m` and `spacing_deg` of it (a greedy cover in label order). `features`: SIFT keypoints
    detected per keyframe; those without depth (or over 32.7 m from the camera) are dropped.
    `subset` / `seed`: the frames drawn from (``larpose.data.subsets.sample_subset``, the same draw
    as ``larpose train --subset --seed``). `descriptor_dims`: principal components kept per
    descriptor, one byte each (``DescriptorCode``); 128 stores SIFT as it is. `contrast_threshold`:
    SIFT's, for the keyframes and for the queries matched against them (OpenCV's default 0.04
    leaves low-texture views, such as stairs, with too few keypoints)."""

    spacing_m: float = 0.75
    spacing_deg: float = 45.0
    features: int = 500
    subset: float = 1.0
    seed: int = 0
    descriptor_dims: int = 32
    contrast_threshold: float = 0.02


@dataclass(frozen=True)
class MatchConfig:
    """The query side. `views`: keyframes matched per query; `deg_per_m`: degrees that weigh as much as
    a metre when ranking keyframes by distance to the estimate; `ratio`: Lowe's ratio test;
    `reprojection_px`: RANSAC inlier threshold at the references' resolution; `min_inliers`: fewer
    and the estimate is kept; `max_shift_m`: a PnP pose farther than this from the estimate is refused
    (on validation most wrong PnP poses are matches to repeated structure, a shelf unit over)."""

    views: int = 5
    fallback_views: int = 10
    """Keyframes matched when the nearest `views` give too few correspondences or inliers (the same
    query keypoints, their matches kept); at most `views`: no second try."""
    features: int = 1000
    deg_per_m: float = 30.0
    ratio: float = 0.75
    reprojection_px: float = 3.0
    ransac_iterations: int = 1000
    min_inliers: int = 20
    max_shift_m: float = 1.0
    pnp: int = cv2.USAC_DEFAULT
    """The robust estimator ``cv2.solvePnPRansac`` runs: an OpenCV USAC method (USAC_DEFAULT: RANSAC
    with local optimisation) or, for the classic RANSAC, the minimal solver's SOLVEPNP_* flag."""


@dataclass(frozen=True)
class DescriptorCode:
    """SIFT descriptors as one byte per principal component: a descriptor d is coded as
    ``round(((d - mean) @ basis - offset) / step)``, each dimension clipped to 0..255 (offset and step
    span the map's 0.1-99.9th percentiles). Matching compares projected query descriptors with
    decoded codes under L2, as it would raw SIFT."""

    mean: np.ndarray
    """(128,) float32"""
    basis: np.ndarray
    """(128, D) float32, orthonormal columns, leading components first"""
    offset: np.ndarray
    """(D,) float32"""
    step: np.ndarray
    """(D,) float32"""

    @classmethod
    def fit(cls, descriptors_f128: np.ndarray, dims: int) -> DescriptorCode:
        """The `dims` leading principal components of the descriptors and their coded range."""
        data = descriptors_f128.astype(np.float64)
        mean = data.mean(axis=0)
        _, vectors = np.linalg.eigh(np.cov(data - mean, rowvar=False))
        basis = vectors[:, ::-1][:, :dims]
        low, high = np.percentile((data - mean) @ basis, [0.1, 99.9], axis=0)
        return cls(mean.astype(np.float32), basis.astype(np.float32), low.astype(np.float32),
                   (np.maximum(high - low, 1e-6) / 255).astype(np.float32))

    def project(self, descriptors_f128: np.ndarray) -> np.ndarray:
        """(K, D) float32 coordinates of (K, 128) descriptors."""
        return (descriptors_f128.astype(np.float32) - self.mean) @ self.basis

    def encode(self, descriptors_f128: np.ndarray) -> np.ndarray:
        """(K, D) uint8 codes."""
        return np.clip(np.rint((self.project(descriptors_f128) - self.offset) / self.step), 0, 255).astype(np.uint8)

    def decode(self, codes_kd: np.ndarray) -> np.ndarray:
        """(K, D) float32 coordinates of codes."""
        return codes_kd.astype(np.float32) * self.step + self.offset


def _point_offsets(view_t: np.ndarray, view_start: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(F, 3) int16 offsets (`POINT_UNIT_M`, rounded) of world points from their keyframes' centres."""
    owner = np.repeat(np.arange(len(view_t)), np.diff(view_start))
    return np.rint((points.astype(np.float64) - view_t[owner]) / POINT_UNIT_M).astype(np.int16)


def _points_from_offsets(view_t: np.ndarray, view_start: np.ndarray, offset_units: np.ndarray) -> np.ndarray:
    """(F, 3) float32 world points from int16 offsets (`POINT_UNIT_M`) to their keyframes' centres."""
    owner = np.repeat(np.arange(len(view_t)), np.diff(view_start))
    return (view_t[owner] + offset_units.astype(np.float64) * POINT_UNIT_M).astype(np.float32)


@dataclass(frozen=True)
class ReferenceViews:
    """Keyframes of every scene, their features concatenated.

    scenes: scene names (index = scene id, as the bundle's). view_scene (V,) int64; view_t (V, 3),
    view_q (V, 4) float64 camera-to-world poses; view_start (V + 1,) int64 offsets into the feature
    arrays; descriptors (F, D) uint8: codes of `code`, or SIFT itself (D = 128) without one;
    points_world (F, 3) float32 metres. intrinsics: the references' camera (queries are assumed to
    share it, resized)."""

    scenes: tuple[str, ...]
    view_scene: np.ndarray
    view_t: np.ndarray
    view_q: np.ndarray
    view_start: np.ndarray
    descriptors: np.ndarray
    points_world: np.ndarray
    intrinsics: Intrinsics
    keyframes: KeyframeConfig
    code: DescriptorCode | None = None

    def __post_init__(self) -> None:
        views = len(self.view_scene)
        if self.view_t.shape != (views, 3) or self.view_q.shape != (views, 4) or self.view_start.shape != (views + 1,):
            raise ValueError("reference views: per-view arrays disagree in length")
        dims = DESCRIPTOR_BYTES if self.code is None else self.code.basis.shape[1]
        if self.descriptors.shape != (self.view_start[-1], dims) or self.descriptors.dtype != np.uint8:
            raise ValueError(f"reference views: descriptors must be ({self.view_start[-1]}, {dims}) uint8")
        if self.points_world.shape != (self.view_start[-1], 3):
            raise ValueError("reference views: points_world must have one row per descriptor")
        if np.any(np.diff(self.view_start) < 0) or self.view_start[0] != 0:
            raise ValueError("reference views: view_start must rise from 0")
        if views and not 0 <= self.view_scene.min() <= self.view_scene.max() < len(self.scenes):
            raise ValueError("reference views: a view names an unknown scene")

    def query_descriptors(self, descriptors_f128: np.ndarray) -> np.ndarray:
        """(K, D) float32: a query's SIFT descriptors in the space the views' are matched in."""
        return descriptors_f128.astype(np.float32) if self.code is None else self.code.project(descriptors_f128)

    def view_descriptors(self, view: int) -> np.ndarray:
        """(n, D) float32 descriptors of one keyframe (decoded per view: the map stays uint8 in memory,
        and OpenCV matches float32 ~7x faster than uint8)."""
        codes = self.descriptors[self.view_start[view]:self.view_start[view + 1]]
        return codes.astype(np.float32) if self.code is None else self.code.decode(codes)

    def to_bytes(self) -> bytes:
        """The npz: points as int16 offsets from their keyframe (``_point_offsets``, as
        `build_reference_views` rounds them), the code's arrays beside the descriptors."""
        offsets = _point_offsets(self.view_t, self.view_start, self.points_world)
        code = {} if self.code is None else {f"code_{k}": v for k, v in asdict(self.code).items()}
        buffer = io.BytesIO()
        np.savez_compressed(
            buffer, scenes=np.array(self.scenes), view_scene=self.view_scene, view_t=self.view_t,
            view_q=self.view_q, view_start=self.view_start, descriptors=self.descriptors,
            point_offsets=offsets, intrinsics=np.array(list(asdict(self.intrinsics).values())),
            keyframes=np.array(list(asdict(self.keyframes).values())), **code)
        return buffer.getvalue()

    @classmethod
    def read(cls, path: str | Path) -> ReferenceViews:
        path = Path(path)
        try:
            with path.open("rb") as file, np.load(file, allow_pickle=False) as z:
                w, h, *rest = z["intrinsics"].tolist()
                view_t, view_start = z["view_t"], z["view_start"].astype(np.int64)
                # older files hold float32 points (`points_world`) and raw SIFT
                points = (z["points_world"] if "points_world" in z.files
                          else _points_from_offsets(view_t, view_start, z["point_offsets"]))
                code = (DescriptorCode(*(z[f"code_{k}"] for k in ("mean", "basis", "offset", "step")))
                        if "code_basis" in z.files else None)
                return cls(
                    scenes=tuple(str(s) for s in z["scenes"]), view_scene=z["view_scene"].astype(np.int64),
                    view_t=view_t, view_q=z["view_q"], view_start=view_start,
                    descriptors=z["descriptors"], points_world=points,
                    intrinsics=Intrinsics(int(w), int(h), *rest),
                    keyframes=_keyframe_config(z["keyframes"].tolist()), code=code)
        except (OSError, KeyError, ValueError, TypeError, EOFError, zipfile.BadZipFile, zlib.error) as exc:
            raise BundleError(path, f"invalid reference views: {exc}") from None


def _keyframe_config(values: list[float]) -> KeyframeConfig:
    """The stored KeyframeConfig. Older files hold fewer values: the first three (before `subset` and
    `seed`), five (before `descriptor_dims`: raw SIFT) or six (before `contrast_threshold`: OpenCV's
    0.04); the missing ones are what those files were."""
    written_before = (1.0, 0, DESCRIPTOR_BYTES, 0.04)
    spacing_m, spacing_deg, features, subset, seed, dims, contrast = [*values, *written_before[len(values) - 3:]]
    return KeyframeConfig(spacing_m, spacing_deg, int(features), subset, int(seed), int(dims), contrast)


def sift(features: int, contrast_threshold: float) -> cv2.SIFT:
    """OpenCV SIFT keeping the `features` strongest keypoints above the contrast threshold."""
    return cv2.SIFT_create(nfeatures=features, contrastThreshold=contrast_threshold)


def detect(detector: cv2.SIFT, gray_hw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((K, 2) float32 keypoint pixel coordinates, (K, 128) float32 descriptors) of a uint8 image.
    OpenCV's SIFT rounds its descriptor entries to 0..255, so uint8 stores them exactly."""
    keypoints, descriptors = detector.detectAndCompute(gray_hw, None)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2), np.float32), np.zeros((0, DESCRIPTOR_BYTES), np.float32)
    return cv2.KeyPoint.convert(keypoints).reshape(-1, 2), descriptors


def select_keyframes(t_n3: np.ndarray, q_n4: np.ndarray, config: KeyframeConfig) -> np.ndarray:
    """Indices of the greedy cover: a frame is kept unless a kept one is within both spacings."""
    kept: list[int] = []
    for i in range(len(t_n3)):
        if kept:
            near = position_error_m(t_n3[kept], t_n3[i]) <= config.spacing_m
            if near.any() and (orientation_error_deg(q_n4[kept][near], q_n4[i]) <= config.spacing_deg).any():
                continue
        kept.append(i)
    return np.array(kept, dtype=np.int64)


def lift_to_world(uv_k2: np.ndarray, depth_m_hw: np.ndarray, intrinsics: Intrinsics, t: np.ndarray,
                  q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((K, 3) world points, (K,) bool valid) of keypoints through the nearest pixel's depth."""
    u = np.clip(np.rint(uv_k2[:, 0]).astype(int), 0, depth_m_hw.shape[1] - 1)
    v = np.clip(np.rint(uv_k2[:, 1]).astype(int), 0, depth_m_hw.shape[0] - 1)
    z = depth_m_hw[v, u]
    cam = np.stack([(uv_k2[:, 0] - intrinsics.cx) / intrinsics.fx * z,
                    (uv_k2[:, 1] - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
    return cam @ quat_to_rotmat(q).T + t, z > 0


def build_reference_views(data_dir: str | Path, scenes: list[str], config: KeyframeConfig = KeyframeConfig()
                          ) -> ReferenceViews:
    """Keyframes of `data_dir`'s training split (color and depth PNGs, intrinsics.json) for `scenes`."""
    data_dir = Path(data_dir)
    labels = sample_subset(load_split(data_dir, "train"), config.subset, config.seed)
    intrinsics = Intrinsics.for_dataset(data_dir)
    detector = sift(config.features, config.contrast_threshold)
    view_scene, view_t, view_q, counts, descriptors, points = [], [], [], [0], [], []
    reach = np.iinfo(np.int16).max * POINT_UNIT_M
    for scene_id, scene in enumerate(scenes):
        rows = np.flatnonzero(labels.scene == scene)
        if not len(rows):
            raise ValueError(f"{data_dir}: no training frames of scene {scene!r}")
        keep = rows[select_keyframes(labels.t[rows], labels.q[rows], config)]
        for i in tqdm(keep, desc=f"reference views {scene}", unit="view", leave=False):
            color = data_dir / labels.img_path[i]
            depth_path = color.with_name(color.name.replace(".color.png", ".depth.png"))
            with Image.open(color) as image:
                uv, desc = detect(detector, np.asarray(image.convert("L")))
            with Image.open(depth_path) as depth:
                depth_m = np.asarray(depth, dtype=np.float64) * intrinsics.depth_unit_m
            xyz, valid = lift_to_world(uv, depth_m, intrinsics, labels.t[i], labels.q[i])
            valid &= np.all(np.abs(xyz - labels.t[i]) < reach, axis=1)
            view_scene.append(scene_id)
            view_t.append(labels.t[i])
            view_q.append(labels.q[i])
            counts.append(int(valid.sum()))
            descriptors.append(desc[valid])
            points.append(xyz[valid])
    view_t_v3, view_start = np.array(view_t), np.cumsum(counts).astype(np.int64)
    sift_f128 = np.concatenate(descriptors)
    code = None if config.descriptor_dims >= DESCRIPTOR_BYTES else DescriptorCode.fit(sift_f128, config.descriptor_dims)
    return ReferenceViews(
        scenes=tuple(scenes), view_scene=np.array(view_scene, np.int64), view_t=view_t_v3,
        view_q=np.array(view_q), view_start=view_start,
        descriptors=sift_f128.astype(np.uint8) if code is None else code.encode(sift_f128),
        points_world=_points_from_offsets(view_t_v3, view_start,
                                          _point_offsets(view_t_v3, view_start, np.concatenate(points))),
        intrinsics=intrinsics, keyframes=config, code=code)


def write_reference_views(bundle_dir: str | Path, views: ReferenceViews) -> FileSpec:
    """Write ``bundle_dir/reference_views.npz`` atomically, mode 0644; returns its FileSpec."""
    os.chmod(atomic_write_bytes(Path(bundle_dir) / REFERENCE_VIEWS_NAME, views.to_bytes()), 0o644)
    return file_spec(bundle_dir, REFERENCE_VIEWS_NAME)


def load_reference_views(bundle_dir: str | Path, spec: FileSpec | None, scenes: list[str]
                         ) -> ReferenceViews | None:
    """The reference views a manifest lists (checksum verified by ``load_manifest``), None without;
    a BundleError when they describe other `scenes` than the bundle's."""
    if spec is None:
        return None
    path = Path(bundle_dir) / spec.file
    views = ReferenceViews.read(path)
    if list(views.scenes) != list(scenes):
        raise BundleError(path, f"reference views of scenes {list(views.scenes)}, the bundle's are {list(scenes)}")
    return views


def add_reference_views(bundle_dir: str | Path, data_dir: str | Path, config: KeyframeConfig = KeyframeConfig(),
                        overwrite: bool = False) -> Path:
    """Build the reference views of `data_dir`'s training split for an existing bundle's scenes, write
    them, list them with their sha256 in the manifest, verify; returns the file's path."""
    bundle_dir = Path(bundle_dir)
    manifest = load_manifest(bundle_dir, verify=True)
    if manifest.reference_views is not None and not overwrite:
        raise BundleError(bundle_dir / manifest.reference_views.file, "the bundle has reference views; pass overwrite")
    spec = write_reference_views(bundle_dir, build_reference_views(data_dir, manifest.scenes, config))
    os.chmod(write_manifest(bundle_dir, manifest.model_copy(update={"reference_views": spec})), 0o644)
    load_manifest(bundle_dir, verify=True)
    return bundle_dir / spec.file


@dataclass(frozen=True)
class QueryFeatures:
    """A query's SIFT keypoints: uv_k2 (K, 2) float32 pixels at the references' resolution,
    descriptors_kd (K, D) float32 in the views' space (``ReferenceViews.query_descriptors``)."""

    uv_k2: np.ndarray
    descriptors_kd: np.ndarray


@dataclass(frozen=True)
class MatchResult:
    """pose: (7,) [t, q] from PnP, or None when the estimate stands (`reason` says why).
    correspondences: 2D-3D matches that passed the ratio test; inliers: RANSAC's; views: keyframe ids."""

    pose: np.ndarray | None
    correspondences: int
    inliers: int
    views: tuple[int, ...]
    reason: MatchRefusal | None = None

    @property
    def accepted(self) -> bool:
        """Whether the PnP pose replaces the estimate."""
        return self.pose is not None


class Matcher:
    """Refines a pose of a scene by matching a query image against the nearest reference views.

    Keeps no per-call state (OpenCV's detector is made per call, a few microseconds), so one
    instance serves concurrent threads, as the Localizer does. ``refine`` is ``features`` then
    ``refine_features``: only the second needs the pose."""

    def __init__(self, references: ReferenceViews, config: MatchConfig = MatchConfig()):
        self.references = references
        self.config = config

    def nearest_views(self, scene_id: int, pose_7: np.ndarray, count: int) -> np.ndarray:
        """Ids of the scene's `count` keyframes nearest to the pose (metres + degrees / deg_per_m)."""
        refs = self.references
        ids = np.flatnonzero(refs.view_scene == scene_id)
        cost = (position_error_m(refs.view_t[ids], pose_7[:3])
                + orientation_error_deg(refs.view_q[ids], pose_7[3:]) / self.config.deg_per_m)
        return ids[np.argsort(cost, kind="stable")[:count]]

    def features(self, image: Image.Image) -> QueryFeatures | None:
        """SIFT keypoints of `image` (RGB) at the references' resolution, at their contrast threshold;
        None when its aspect ratio is not theirs. Needs no pose: the Localizer runs it beside the graphs."""
        intrinsics = self.references.intrinsics
        if image.width * intrinsics.height != image.height * intrinsics.width:
            return None
        if image.size != (intrinsics.width, intrinsics.height):
            image = image.resize((intrinsics.width, intrinsics.height), Image.BILINEAR)
        uv, sift_k128 = detect(sift(self.config.features, self.references.keyframes.contrast_threshold),
                               np.asarray(image.convert("L")))
        return QueryFeatures(uv, self.references.query_descriptors(sift_k128))

    def refine(self, image: Image.Image, scene_id: int, pose_7: np.ndarray) -> MatchResult:
        """PnP pose of `image` (RGB, the references' aspect ratio) from keyframes near `pose_7`."""
        return self.refine_features(self.features(image), scene_id, pose_7)

    def refine_features(self, query: QueryFeatures | None, scene_id: int, pose_7: np.ndarray) -> MatchResult:
        """``refine`` from the query's ``features`` (None: an image of another aspect ratio)."""
        if query is None:
            return MatchResult(None, 0, 0, (), "other_aspect_ratio")
        cfg = self.config
        pose_7 = np.asarray(pose_7, np.float64)
        ranked = self.nearest_views(scene_id, pose_7, max(cfg.views, cfg.fallback_views))
        image_pts, world_pts = self._match(query, ranked[: cfg.views])
        result = self._solve(image_pts, world_pts, ranked[: cfg.views], pose_7[:3])
        if result.reason in ("too_few_correspondences", "too_few_inliers") and len(ranked) > cfg.views:
            more_image, more_world = self._match(query, ranked[cfg.views:])
            result = self._solve(np.concatenate([image_pts, more_image]), np.concatenate([world_pts, more_world]),
                                 ranked, pose_7[:3])
        return result

    def _match(self, query: QueryFeatures, views: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((n, 2) image points, (n, 3) world points) of the query's ratio-test matches in `views`.

        Brute force per view as squared L2 distances, |q|^2 + |r|^2 - 2 q.r (the same matches as
        OpenCV's BFMatcher.knnMatch, 1.3-3x faster as measured: no Python object per match), the product by
        ``cv2.gemm``, whose threads are OpenCV's, not a BLAS pool beside onnxruntime's."""
        refs, ratio_sq = self.references, self.config.ratio ** 2
        desc_kd = query.descriptors_kd
        query_sq = np.einsum("kd,kd->k", desc_kd, desc_kd)[:, None]
        rows = np.arange(len(desc_kd))
        image_pts, world_pts = [np.zeros((0, 2), np.float32)], [np.zeros((0, 3), np.float32)]
        for view in views:
            start, stop = refs.view_start[view], refs.view_start[view + 1]
            if len(desc_kd) == 0 or stop - start < 2:
                continue
            ref_nd = refs.view_descriptors(view)
            dist_sq = cv2.gemm(desc_kd, ref_nd, -2.0, None, 0.0, flags=cv2.GEMM_2_T)
            dist_sq += query_sq
            dist_sq += np.einsum("nd,nd->n", ref_nd, ref_nd)
            best = dist_sq.argmin(axis=1)
            best_sq = np.maximum(dist_sq[rows, best], 0)
            dist_sq[rows, best] = np.inf
            ok = best_sq < ratio_sq * np.maximum(dist_sq.min(axis=1), 0)
            image_pts.append(query.uv_k2[ok])
            world_pts.append(refs.points_world[start + best[ok]])
        return np.concatenate(image_pts), np.concatenate(world_pts)

    def _solve(self, image_n2: np.ndarray, world_n3: np.ndarray, views: np.ndarray, position_m: np.ndarray
               ) -> MatchResult:
        """PnP (robust, then LM on the inliers) from the 2D-3D matches; the pose is refused farther
        than `max_shift_m` from `position_m`."""
        cfg, refs = self.config, self.references
        views_t = tuple(int(v) for v in views)
        if len(image_n2) < max(cfg.min_inliers, 4):
            return MatchResult(None, len(image_n2), 0, views_t, "too_few_correspondences")
        image_n2, world_n3 = image_n2.astype(np.float64), world_n3.astype(np.float64)
        camera = refs.intrinsics.K()
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            world_n3, image_n2, camera, None, iterationsCount=cfg.ransac_iterations,
            reprojectionError=cfg.reprojection_px, flags=cfg.pnp)
        count = 0 if inliers is None else len(inliers)
        if not ok or count < cfg.min_inliers:
            return MatchResult(None, len(image_n2), count, views_t, "too_few_inliers")
        rvec, tvec = cv2.solvePnPRefineLM(world_n3[inliers[:, 0]], image_n2[inliers[:, 0]], camera, None, rvec, tvec)
        cam_from_world = cv2.Rodrigues(rvec)[0]
        t = -cam_from_world.T @ tvec.ravel()
        if position_error_m(t, position_m) > cfg.max_shift_m:
            return MatchResult(None, len(image_n2), count, views_t, "far_from_estimate")
        return MatchResult(np.concatenate([t, rotmat_to_quat(cam_from_world.T)]), len(image_n2), count, views_t)
