"""Pose baselines every result is reported beside: chance, image retrieval and the oracle nearest view.

- chance: the centroid and mean rotation (larpose.pose.quat_mean) of the training frames of the
  estimated scene: what knowing only the scene gives;
- retrieval: the pose of the training frame most similar by a global descriptor (GeM-pooled last
  map of the ImageNet EfficientNet-Lite0, cosine similarity, over every scene's training frames),
  top-1 and the average of the top-k poses: the baseline APR papers compare with (DenseVLAD, NetVLAD);
- oracle: the training frame nearest the ground truth in pose (larpose.data.coverage.nearest_views)
  within the true scene: the bound of any retrieval over these training frames.

Descriptors depend only on the frames and RetrievalConfig; they are cached in
RUN_DIR/cache/retrieval_<split>.pt, keyed by both.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from larpose.data.coverage import nearest_views
from larpose.pose import quat_mean
from models.efficientnet_lite import IMAGENET_WEIGHTS_MEAN, IMAGENET_WEIGHTS_STD, EfficientNetLite0, load_imagenet_weights
from training.checkpoint import save_tensors
from training.datasets import Split, inference_batches
from training.transforms import load_rgb, normalize, resize_shorter, to_tensor

@dataclass(frozen=True)
class RetrievalConfig:
    """Whole frame, shorter side `resize` px, ImageNet Lite0 up to its 1280-channel head map,
    GeM with exponent `gem_p`, L2-normalised; `top_k` poses averaged for retrieval_topk."""

    resize: int = 160
    gem_p: float = 3.0
    top_k: int = 5
    batch_size: int = 32


def gem(maps_bchw: torch.Tensor, p: float, eps: float = 1e-6) -> torch.Tensor:
    """Generalised-mean pooling (B, C): (mean x^p)^(1/p) over the spatial positions."""
    return maps_bchw.clamp(min=eps).pow(p).mean(dim=(2, 3)).pow(1.0 / p)


class GlobalDescriptor:
    """L2-normalised GeM descriptors (N, 1280) of frames, from the ImageNet Lite0 (eval mode)."""

    def __init__(self, config: RetrievalConfig = RetrievalConfig()):
        self.config = config
        self.net = EfficientNetLite0(last_feature="reduction_5")
        load_imagenet_weights(self.net)
        self.net.eval()

    @torch.no_grad()
    def __call__(self, data_dir: Path, img_paths: np.ndarray, desc: str = "descriptors") -> np.ndarray:
        out = []
        for rows in tqdm(inference_batches(len(img_paths), self.config.batch_size), desc=desc, unit="batch",
                         leave=False):
            batch = torch.stack([
                normalize(to_tensor(resize_shorter(load_rgb(data_dir / img_paths[r]), self.config.resize)),
                          IMAGENET_WEIGHTS_MEAN, IMAGENET_WEIGHTS_STD)
                for r in rows
            ])
            pooled = gem(self.net.forward_features(batch, ("reduction_5",))["reduction_5"], self.config.gem_p)
            out.append(torch.nn.functional.normalize(pooled, dim=1).numpy())
        return np.concatenate(out) if out else np.zeros((0, 1280), dtype=np.float32)


def cached_descriptors(run_dir: Path, split_name: str, data_dir: Path, split: Split, describe: GlobalDescriptor) -> np.ndarray:
    """describe() over the split's frames, cached in RUN_DIR/cache/retrieval_<split>.pt (keyed by the
    frames' paths and poses: a held-out render reuses the paths of the test walks, not their poses)."""
    digest = hashlib.sha256("\n".join(split.labels.img_path.tolist()).encode())
    digest.update(split.poses.tobytes())
    digest.update(repr(asdict(describe.config)).encode())
    key = digest.hexdigest()
    path = run_dir / "cache" / f"retrieval_{split_name}.pt"
    if path.is_file():
        cached = torch.load(path, map_location="cpu", weights_only=True)
        if cached.get("key") == key:
            return cached["descriptors"].numpy()
    descriptors = describe(data_dir, split.labels.img_path, desc=f"retrieval descriptors ({split_name})")
    save_tensors(path, {"key": key, "descriptors": torch.from_numpy(descriptors)})
    return descriptors


def retrieval_poses(query: np.ndarray, database: np.ndarray, train: Split, top_k: int) -> dict[str, np.ndarray]:
    """{"retrieval_top1", "retrieval_topk"}: (N, 7) poses of the most similar training frames
    (descriptors (N, D) and (M, D), unit length: cosine similarity = dot product)."""
    similarity = query @ database.T
    k = min(top_k, len(database))
    top = np.argsort(-similarity, axis=1)[:, :k]
    poses = train.poses.astype(np.float64)
    mean_t = poses[top, :3].mean(axis=1)
    mean_q = np.stack([quat_mean(poses[row, 3:]) for row in top])
    return {"retrieval_top1": poses[top[:, 0]], "retrieval_topk": np.concatenate([mean_t, mean_q], axis=1)}


def chance_poses(scene_est: np.ndarray, train: Split) -> np.ndarray:
    """(N, 7): each frame at its estimated scene's training centroid with the mean training rotation."""
    poses = train.poses.astype(np.float64)
    per_scene = {}
    for scene in np.unique(scene_est):
        rows = train.scene_ids == scene
        if not rows.any():  # a scene without training frames: the centroid of all
            rows = np.ones(len(train), dtype=bool)
        per_scene[int(scene)] = np.concatenate([poses[rows, :3].mean(axis=0), quat_mean(poses[rows, 3:])])
    return np.stack([per_scene[int(s)] for s in scene_est]) if len(scene_est) else np.zeros((0, 7))


def oracle_poses(frames: Split, train: Split) -> np.ndarray:
    """(N, 7): the training pose nearest each frame's ground truth within its true scene."""
    out = np.zeros((len(frames), 7))
    poses = train.poses.astype(np.float64)
    for scene in np.unique(frames.scene_ids):
        rows, candidates = np.flatnonzero(frames.scene_ids == scene), np.flatnonzero(train.scene_ids == scene)
        near = nearest_views(frames.labels.t[rows], frames.labels.q[rows], poses[candidates, :3], poses[candidates, 3:])
        out[rows] = poses[candidates[near.index]]
    return out


def baseline_poses(run_dir: Path, data_dir: Path, split_name: str, frames: Split, train: Split,
                   scene_est: np.ndarray, config: RetrievalConfig = RetrievalConfig(),
                   frames_dir: Path | None = None) -> dict[str, np.ndarray]:
    """Every baseline of ``larpose.metrics.BASELINES`` over `frames` (images under `frames_dir`,
    default `data_dir`), with `train` (images under `data_dir`) as the database."""
    describe = GlobalDescriptor(config)
    query = cached_descriptors(run_dir, split_name, frames_dir or data_dir, frames, describe)
    database = cached_descriptors(run_dir, "train", data_dir, train, describe)
    out = {"chance": chance_poses(scene_est, train)}
    out.update(retrieval_poses(query, database, train, config.top_k))
    out["oracle"] = oracle_poses(frames, train)
    return out
