"""Training pairs for relative pose regression: CamNet-style overlap pairs and perturbed-pose pairs.

A pair is (query a, reference b, rel = relative_pose(a -> b)): t_rel = t_b - t_a (world frame),
R_rel = R_a^T R_b, the target of every RPR here (research notes §3.4).

CamNet pairs (reference ``parse_7scenes_training_pairs.py``, "function from CamNet basecode"): for
every train image j of a scene (n images) the candidates are k in range(s_j, n, n // 100) with a
random start s_j in [0, n // 100) (the reference's inclusive upper end only drops candidate 0; the
stride is at least 1, where the reference failed for n < 100). Both overlap ratios come from reprojecting a pixel subsample
with valid depth into the other camera; a pair is kept when

    (r1 > 0.4 and r2 > 0.4 and angle < 30) or (r1 > 0.3 and r2 > 0.3 and angle > 60)
    or (0.05 < r1 < 0.25 and 0.05 < r2 < 0.25)

(angle = rotation angle of R_a^T R_b, degrees). Fixed here against the reference: the depth is read
from the ``.depth.png`` (the reference read the colour image as 8-bit "depth"), the dataset's own
intrinsics are used (not the hard-coded Kinect K), points behind the other camera do not count as
overlap, no row is ever half-written, a frame is never paired with itself, the last frame is a
query too, and the angle is clamped.

Perturbed pairs: the reference pose is the query's ground truth moved by Gaussian noise shaped like
the APR's own errors (per-axis position RMS, rotation-angle RMS), scaled per sample; no reference
image exists, which a PAE-based RPR does not need.

Pairs are stored in the reference CSV format (header ``img_path_a,scene_a,scene_id_a,x1_a,...``);
perturbed pairs leave ``img_path_b`` empty.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from larpose.data.intrinsics import Intrinsics
from larpose.data.labels_csv import LabelTable
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import read_depth_png
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_write_text
from larpose.pose import (
    invert_relative_pose,
    join_pose,
    normalize_quat,
    orientation_error_deg,
    pose_to_matrix,
    quat_multiply,
    relative_pose,
    rotation_angle_deg,
    rotation_vector_quat,
)

_POSE_COLUMNS = ("x1", "x2", "x3", "q1", "q2", "q3", "q4")
PAIRS_HEADER = (
    ("img_path_a", "scene_a", "scene_id_a") + tuple(f"{c}_a" for c in _POSE_COLUMNS)
    + ("img_path_b", "scene_b", "scene_id_b") + tuple(f"{c}_b" for c in _POSE_COLUMNS)
    + tuple(f"{c}_ab" for c in _POSE_COLUMNS)
)


@dataclass(frozen=True)
class CamNetPairsConfig:
    """stride_divisor: candidate stride n // stride_divisor (reference 100); grid_cols x grid_rows:
    the pixel subsample reprojected (the reference took every 10th pixel of 640x480, 64 x 48)."""

    stride_divisor: int = 100
    grid_cols: int = 64
    grid_rows: int = 48


@dataclass(frozen=True)
class Perturbation:
    """Noise of perturbed reference poses: t += N(0, diag(position_std_m^2)) and a rotation by a
    rotation vector with i.i.d. N(0, (rotation_rms_deg / sqrt 3)^2) components, so E[angle^2] =
    rotation_rms_deg^2; each sample's noise is multiplied by a factor uniform in scale_range."""

    position_std_m: tuple[float, float, float] = (0.3, 0.3, 0.3)
    rotation_rms_deg: float = 10.0
    scale_range: tuple[float, float] = (0.25, 2.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_std_m", tuple(float(v) for v in self.position_std_m))
        object.__setattr__(self, "scale_range", tuple(float(v) for v in self.scale_range))


@dataclass(frozen=True, eq=False)
class Pairs:
    """P pairs as parallel arrays. index_a / index_b: rows of the label table the pairs were made
    from (index_b = -1: no reference image). pose_*: (P, 7) [t, q]; rel: (P, 7) a -> b."""

    index_a: np.ndarray
    index_b: np.ndarray
    scene_id: np.ndarray
    pose_a: np.ndarray
    pose_b: np.ndarray
    rel: np.ndarray

    def __len__(self) -> int:
        return len(self.index_a)

    def select(self, indices: np.ndarray) -> Pairs:
        return Pairs(*(getattr(self, f)[indices] for f in _PAIR_FIELDS))


_PAIR_FIELDS = ("index_a", "index_b", "scene_id", "pose_a", "pose_b", "rel")


def concat_pairs(parts: list[Pairs]) -> Pairs:
    """The pairs of several tables, one after another."""
    if not parts:
        raise ValueError("concat_pairs needs at least one table")
    return Pairs(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PAIR_FIELDS))


def keep_pair(r1: np.ndarray, r2: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """The reference's keep rule (boolean, elementwise)."""
    r1, r2, angle = np.asarray(r1), np.asarray(r2), np.asarray(angle_deg)
    return (
        ((r1 > 0.4) & (r2 > 0.4) & (angle < 30))
        | ((r1 > 0.3) & (r2 > 0.3) & (angle > 60))
        | ((r1 > 0.05) & (r1 < 0.25) & (r2 > 0.05) & (r2 < 0.25))
    )


def depth_path_of(color_path: str | Path) -> Path:
    """``frame-XXXXXX.depth.png`` beside ``frame-XXXXXX.color.png``."""
    color_path = Path(color_path)
    if not color_path.name.endswith(".color.png"):
        raise DatasetFormatError(color_path, "expected a 7Scenes colour image name ending in .color.png")
    return color_path.with_name(color_path.name[: -len(".color.png")] + ".depth.png")


def pixel_grid(intrinsics: Intrinsics, cols: int, rows: int) -> np.ndarray:
    """(M, 2) integer pixel indices (u, v) of an evenly spaced cols x rows subsample (capped at the size)."""
    us = np.unique(np.linspace(0, intrinsics.width - 1, min(cols, intrinsics.width)).round().astype(np.int64))
    vs = np.unique(np.linspace(0, intrinsics.height - 1, min(rows, intrinsics.height)).round().astype(np.int64))
    u, v = np.meshgrid(us, vs, indexing="xy")
    return np.stack([u.ravel(), v.ravel()], axis=-1)


def backproject(depth_m: np.ndarray, uv_m2: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (M, 3) metres at the pixels uv (M, 2) and their validity (M,) (depth > 0)."""
    z = depth_m[uv_m2[:, 1], uv_m2[:, 0]].astype(np.float64)
    x = (uv_m2[:, 0] - intrinsics.cx) / intrinsics.fx * z
    y = (uv_m2[:, 1] - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1), z > 0


def overlap_ratio(points_world_bm3: np.ndarray, valid_bm: np.ndarray, world_from_cam_b44: np.ndarray,
                  intrinsics: Intrinsics) -> np.ndarray:
    """(B,) fraction of each source's valid points (B, M, 3, world frame) that land inside the image
    of camera b (in front of it, pixel centre within [-0.5, size - 0.5)). 0 if no valid point."""
    rot_b33 = world_from_cam_b44[:, :3, :3]
    t_b3 = world_from_cam_b44[:, :3, 3]
    cam_bm3 = np.einsum("bji,bmj->bmi", rot_b33, points_world_bm3 - t_b3[:, None, :])  # R^T (X - t)
    z = cam_bm3[..., 2]
    safe_z = np.where(z > 1e-9, z, 1.0)
    u = intrinsics.fx * cam_bm3[..., 0] / safe_z + intrinsics.cx
    v = intrinsics.fy * cam_bm3[..., 1] / safe_z + intrinsics.cy
    inside = (z > 1e-9) & (u >= -0.5) & (u < intrinsics.width - 0.5) & (v >= -0.5) & (v < intrinsics.height - 0.5)
    count = valid_bm.sum(-1)
    return np.where(count > 0, (inside & valid_bm).sum(-1) / np.maximum(count, 1), 0.0)


def _world_points(data_dir: Path, labels: LabelTable, rows: np.ndarray, intrinsics: Intrinsics,
                  config: CamNetPairsConfig) -> tuple[np.ndarray, np.ndarray]:
    """World-frame subsample points (n, M, 3) and validity (n, M) of the frames `rows`, from depth."""
    uv = pixel_grid(intrinsics, config.grid_cols, config.grid_rows)
    world_from_cam = pose_to_matrix(labels.t[rows], labels.q[rows])
    points = np.zeros((len(rows), len(uv), 3))
    valid = np.zeros((len(rows), len(uv)), dtype=bool)
    for i, row in enumerate(rows):
        path = depth_path_of(data_dir / labels.img_path[row])
        depth = read_depth_png(path, intrinsics.depth_unit_m)
        if depth.shape != (intrinsics.height, intrinsics.width):
            raise DatasetFormatError(path, f"depth is {depth.shape[1]}x{depth.shape[0]}, intrinsics say "
                                           f"{intrinsics.width}x{intrinsics.height}")
        cam, valid[i] = backproject(depth, uv, intrinsics)
        points[i] = cam @ world_from_cam[i, :3, :3].T + world_from_cam[i, :3, 3]
    return points, valid


def camnet_pairs(data_dir: str | Path, labels: LabelTable, scene_list: SceneList, intrinsics: Intrinsics,
                 config: CamNetPairsConfig = CamNetPairsConfig(), seed: int = 0) -> Pairs:
    """CamNet overlap pairs among the frames of `labels`, scene by scene (label order); `seed` draws
    the candidates' start offsets."""
    data_dir = Path(data_dir)
    rng = np.random.default_rng(seed)
    scene_ids = labels.scene_ids(scene_list)
    chosen_a: list[np.ndarray] = []
    chosen_b: list[np.ndarray] = []
    for scene_id in np.unique(scene_ids):
        rows = np.flatnonzero(scene_ids == scene_id)
        n = len(rows)
        points, valid = _world_points(data_dir, labels, rows, intrinsics, config)
        world_from_cam = pose_to_matrix(labels.t[rows], labels.q[rows])
        rot = world_from_cam[:, :3, :3]
        stride = max(1, n // config.stride_divisor)
        name = scene_list.names[scene_id]
        for j in tqdm(range(n), desc=f"pairs {name}", unit="frame", leave=False):
            k = np.arange(int(rng.integers(0, stride)), n, stride)
            k = k[k != j]
            if len(k) == 0:
                continue
            r1 = overlap_ratio(np.broadcast_to(points[j], (len(k),) + points.shape[1:]),
                               np.broadcast_to(valid[j], (len(k), valid.shape[1])), world_from_cam[k], intrinsics)
            r2 = overlap_ratio(points[k], valid[k], np.broadcast_to(world_from_cam[j], (len(k), 4, 4)), intrinsics)
            angle = rotation_angle_deg(np.swapaxes(rot[j], -1, -2)[None] @ rot[k])
            keep = keep_pair(r1, r2, angle)
            chosen_a.append(np.full(int(keep.sum()), rows[j]))
            chosen_b.append(rows[k[keep]])
    index_a = np.concatenate(chosen_a) if chosen_a else np.zeros(0, np.int64)
    index_b = np.concatenate(chosen_b) if chosen_b else np.zeros(0, np.int64)
    return pairs_from_indices(labels, scene_ids, index_a.astype(np.int64), index_b.astype(np.int64))


def pairs_from_indices(labels: LabelTable, scene_ids: np.ndarray, index_a: np.ndarray, index_b: np.ndarray) -> Pairs:
    """Pairs of label rows a -> b with their ground-truth relative poses."""
    t_rel, q_rel = relative_pose(labels.t[index_a], labels.q[index_a], labels.t[index_b], labels.q[index_b])
    return Pairs(
        index_a=index_a,
        index_b=index_b,
        scene_id=scene_ids[index_a],
        pose_a=join_pose(labels.t[index_a], labels.q[index_a]),
        pose_b=join_pose(labels.t[index_b], labels.q[index_b]),
        rel=join_pose(t_rel, q_rel),
    )


def flip_pairs(pairs: Pairs, mask: np.ndarray) -> Pairs:
    """New pairs with a and b swapped where `mask` (P,) is set, rel replaced by its inverse
    (= relative_pose(b -> a)). Never modifies `pairs` (the reference flipped a numpy view in place,
    so with num_workers=0 a label flipped twice over the epochs drifted away from its images)."""
    mask = np.asarray(mask, dtype=bool)
    if np.any(mask & (pairs.index_b < 0)):
        raise ValueError("cannot flip a pair without a reference image")
    t_inv, q_inv = invert_relative_pose(pairs.rel[:, :3], pairs.rel[:, 3:])
    m1 = mask[:, None]
    return Pairs(
        index_a=np.where(mask, pairs.index_b, pairs.index_a),
        index_b=np.where(mask, pairs.index_a, pairs.index_b),
        scene_id=pairs.scene_id.copy(),
        pose_a=np.where(m1, pairs.pose_b, pairs.pose_a),
        pose_b=np.where(m1, pairs.pose_a, pairs.pose_b),
        rel=np.where(m1, join_pose(t_inv, q_inv), pairs.rel),
    )


def fit_perturbation(t_est: np.ndarray, q_est: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray,
                     scale_range: tuple[float, float] = Perturbation.scale_range) -> Perturbation:
    """Noise shaped like an APR's errors: per-axis RMS of t_est - t_gt (m), RMS of the angle (deg)."""
    position_rms = np.sqrt(np.mean((np.asarray(t_est) - np.asarray(t_gt)) ** 2, axis=0))
    angle = orientation_error_deg(q_est, q_gt)
    return Perturbation(
        position_std_m=tuple(float(v) for v in position_rms),
        rotation_rms_deg=float(np.sqrt(np.mean(angle**2))),
        scale_range=scale_range,
    )


def perturbed_pairs(labels: LabelTable, scene_ids: np.ndarray, rows: np.ndarray, perturbation: Perturbation,
                    rng: np.random.Generator) -> Pairs:
    """One perturbed pair per entry of `rows` (label rows): b = perturbed ground truth of a."""
    n = len(rows)
    t_a, q_a = labels.t[rows], labels.q[rows]
    scale = rng.uniform(*perturbation.scale_range, size=(n, 1))
    t_b = t_a + rng.normal(size=(n, 3)) * np.asarray(perturbation.position_std_m) * scale
    sigma_rad = math.radians(perturbation.rotation_rms_deg) / math.sqrt(3.0)
    q_noise = rotation_vector_quat(rng.normal(size=(n, 3)) * sigma_rad * scale)
    q_b = normalize_quat(quat_multiply(q_a, q_noise))
    t_rel, q_rel = relative_pose(t_a, q_a, t_b, q_b)
    return Pairs(
        index_a=rows.astype(np.int64),
        index_b=np.full(n, -1, dtype=np.int64),
        scene_id=scene_ids[rows],
        pose_a=join_pose(t_a, q_a),
        pose_b=join_pose(t_b, q_b),
        rel=join_pose(t_rel, q_rel),
    )


def write_pairs_csv(path: str | Path, pairs: Pairs, labels: LabelTable, scene_list: SceneList) -> Path:
    """The reference pairs CSV, written atomically (whole rows only, by construction)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(PAIRS_HEADER)
    for i in range(len(pairs)):
        sid = int(pairs.scene_id[i])
        scene = scene_list.names[sid]
        a, b = int(pairs.index_a[i]), int(pairs.index_b[i])
        writer.writerow(
            [labels.img_path[a], scene, sid] + [repr(float(v)) for v in pairs.pose_a[i]]
            + [labels.img_path[b] if b >= 0 else "", scene, sid] + [repr(float(v)) for v in pairs.pose_b[i]]
            + [repr(float(v)) for v in pairs.rel[i]]
        )
    return atomic_write_text(path, out.getvalue())


def read_pairs_csv(path: str | Path, labels: LabelTable, scene_list: SceneList) -> Pairs:
    """Pairs of a reference-format CSV whose images are rows of `labels` (DatasetFormatError naming
    the line when a field is malformed, a scene id disagrees with the scene list, or an image is not
    in the labels)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "pairs file is missing")
    row_of = {str(p): i for i, p in enumerate(labels.img_path)}
    reader = csv.reader(io.StringIO(path.read_text(encoding="utf-8"), newline=""))
    header = next(reader, None)
    if header is None or tuple(h.strip() for h in header) != PAIRS_HEADER:
        raise DatasetFormatError(path, f"header must be {','.join(PAIRS_HEADER)}", line=1)
    index_a, index_b, scene_id, numbers = [], [], [], []
    for row in reader:
        line = reader.line_num
        if not row:
            continue
        if len(row) != len(PAIRS_HEADER):
            raise DatasetFormatError(path, f"expected {len(PAIRS_HEADER)} fields, got {len(row)}", line=line)
        try:
            ids = (int(row[2]), int(row[12]))
            values = [float(v) for v in row[3:10] + row[13:27]]
        except ValueError as exc:
            raise DatasetFormatError(path, f"malformed number ({exc})", line=line) from None
        for sid, name in zip(ids, (row[1], row[11])):
            if not 0 <= sid < len(scene_list) or scene_list.names[sid] != name:
                raise DatasetFormatError(path, f"scene {name!r} with id {sid} disagrees with the scene list", line=line)
        if row[0] not in row_of or (row[10] and row[10] not in row_of):
            raise DatasetFormatError(path, "image is not in the training labels", line=line)
        index_a.append(row_of[row[0]])
        index_b.append(row_of[row[10]] if row[10] else -1)
        scene_id.append(ids[0])
        numbers.append(values)
    values_p21 = np.array(numbers, dtype=np.float64).reshape(-1, 21)
    return Pairs(
        index_a=np.array(index_a, dtype=np.int64),
        index_b=np.array(index_b, dtype=np.int64),
        scene_id=np.array(scene_id, dtype=np.int64),
        pose_a=values_p21[:, :7],
        pose_b=values_p21[:, 7:14],
        rel=values_p21[:, 14:],
    )


def camnet_pairs_file(folder: str | Path, config: CamNetPairsConfig, seed: int, labels: LabelTable) -> Path:
    """The cache file's name encodes what made it: the config, the seed and a hash of the frames."""
    frames = hashlib.sha256("\n".join(labels.img_path.tolist()).encode()).hexdigest()[:12]
    name = f"camnet_pairs_d{config.stride_divisor}_g{config.grid_cols}x{config.grid_rows}_s{seed}_{frames}.csv"
    return Path(folder) / name


def load_or_make_camnet_pairs(path: str | Path, data_dir: str | Path, labels: LabelTable, scene_list: SceneList,
                              config: CamNetPairsConfig = CamNetPairsConfig(), seed: int = 0,
                              overwrite: bool = False) -> Pairs:
    """The cached pairs CSV at `path`, computed and written first if absent (or `overwrite`); in a
    process group by rank 0, the others reading what it wrote."""
    from training import distributed  # torch; this module is numpy-only otherwise

    path = Path(path)
    with distributed.rank_zero_first():
        if path.is_file() and not (overwrite and distributed.is_primary()):
            return read_pairs_csv(path, labels, scene_list)
        pairs = camnet_pairs(data_dir, labels, scene_list, Intrinsics.for_dataset(data_dir), config, seed)
        write_pairs_csv(path, pairs, labels, scene_list)
        return pairs
