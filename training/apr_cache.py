"""Cached outputs of a frozen APR over a split (test transform), shared by the stages after it.

RUN_DIR/cache/apr_latents_<split>.pt holds, per frame: the argmax-scene pose estimate and scene,
that scene's latents, the ground-truth scene's latents and, when a "tokens" RPR needs them, the
image tokens (``SceneLatents.memory``, float16). The key (sha256 of RUN_DIR/apr.pt, the
frame list, the input size) decides whether a cache is still valid.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.ms_transformer import MSTransformer
from training import distributed
from training.checkpoint import save_tensors
from training.datasets import FrameImages, Split, inference_batches
from larpose.provenance import file_sha256
from training.profiles import Profile
from training.transforms import ImageConfig

LATENT_KEYS = ("pose_pred", "scene_pred", "z_x_pred", "z_q_pred", "z_x_gt", "z_q_gt")
MEMORY_KEY = "memory"


@torch.no_grad()
def compute_apr_latents(apr: MSTransformer, images: FrameImages, split: Split, batch_size: int,
                        desc: str = "apr latents", with_memory: bool = False,
                        rows: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The frozen APR over the frames `rows` of `split` (default: all; test transform):
    pose_pred (N, 7) raw pose of the argmax scene, scene_pred (N,) int64, z_*_pred (N, d) that
    scene's latents, z_*_gt (N, d) the ground-truth scene's latents (float32); with_memory: also
    memory (N, M, d) float16, the image tokens."""
    apr.eval()
    rows = np.arange(len(split)) if rows is None else np.asarray(rows)
    chunks: dict[str, list[np.ndarray]] = {k: [] for k in LATENT_KEYS + ((MEMORY_KEY,) if with_memory else ())}
    gt = torch.from_numpy(split.scene_ids)
    for at in tqdm(inference_batches(len(rows), batch_size), desc=desc, unit="batch", leave=False,
                   disable=not distributed.is_primary()):
        batch_rows = rows[at]
        latents = apr.encode(images.test_batch(batch_rows))
        pred = latents.scene_logp.argmax(dim=1)
        for suffix, scene in (("pred", pred), ("gt", gt[batch_rows])):
            index = scene[:, None, None].expand(-1, 1, latents.latent_x_all.shape[-1])
            z_x = torch.gather(latents.latent_x_all, 1, index)[:, 0]
            z_q = torch.gather(latents.latent_q_all, 1, index)[:, 0]
            chunks[f"z_x_{suffix}"].append(z_x.numpy())
            chunks[f"z_q_{suffix}"].append(z_q.numpy())
            if suffix == "pred":
                chunks["pose_pred"].append(apr.forward_heads(z_x, z_q).numpy())
        chunks["scene_pred"].append(pred.numpy())
        if with_memory:
            chunks[MEMORY_KEY].append(latents.memory.to(torch.float16).numpy())
    return {k: np.concatenate(v) for k, v in chunks.items()}


def shared_apr_latents(run_dir: Path, split_name: str, apr: MSTransformer, images: FrameImages, split: Split,
                       batch_size: int, with_memory: bool = False) -> dict[str, np.ndarray]:
    """compute_apr_latents over all of `split`; in a process group each rank computes a block of the
    frames and every rank gets them all (distributed.map_rows, through RUN_DIR/cache)."""
    def block(rows: np.ndarray) -> dict[str, torch.Tensor]:
        latents = compute_apr_latents(apr, images, split, batch_size, f"apr latents ({split_name})", with_memory, rows)
        return {k: torch.from_numpy(v) for k, v in latents.items()}

    scratch = run_dir / "cache" / f"apr_latents_{split_name}.blocks"
    return {k: v.numpy() for k, v in distributed.map_rows(len(split), block, scratch).items()}


def cache_key(apr_path: Path, split: Split, image: ImageConfig) -> str:
    """sha256 of the APR checkpoint, the frames (paths and poses: a held-out render reuses the test
    walks' paths) and the input size (what the latents depend on)."""
    digest = hashlib.sha256(file_sha256(apr_path).encode())
    digest.update("\n".join(split.labels.img_path.tolist()).encode())
    digest.update(split.poses.tobytes())
    digest.update(repr((image.resize, image.crop, image.mean, image.std)).encode())
    return digest.hexdigest()


def cached_apr_latents(run_dir: Path, split_name: str, split: Split, image: ImageConfig,
                       with_memory: bool = False) -> dict[str, np.ndarray] | None:
    """The cached latents of RUN_DIR/apr.pt over `split` (and the memory, where present or
    `with_memory`), or None when absent, stale or without a memory asked for."""
    path = cache_path(run_dir, split_name)
    if not path.is_file():
        return None
    cached = torch.load(path, map_location="cpu", weights_only=True)
    if cached.get("key") != cache_key(run_dir / "apr.pt", split, image) or (with_memory and MEMORY_KEY not in cached):
        return None
    return {k: cached[k].numpy() for k in LATENT_KEYS + (MEMORY_KEY,) if k in cached}


def apr_latents(run_dir: Path, split_name: str, apr: MSTransformer, data_dir: Path, split: Split,
                profile: Profile, with_memory: bool = False) -> dict[str, np.ndarray]:
    """compute_apr_latents, cached in RUN_DIR/cache/apr_latents_<split>.pt (keyed by the APR
    checkpoint's sha256, the frames and the input size; recomputed when any differs, or without
    the memory `with_memory` asks for; in a process group the ranks share the work, shared_apr_latents,
    and rank 0 writes the cache)."""
    cached = cached_apr_latents(run_dir, split_name, split, profile.image, with_memory)
    if cached is not None:
        return cached
    images = FrameImages(data_dir, split.labels, profile.image)
    latents = shared_apr_latents(run_dir, split_name, apr, images, split, profile.eval_batch_size, with_memory)
    write_apr_latents(run_dir, split_name, split, profile, latents)
    return latents


def cache_path(run_dir: Path, split_name: str) -> Path:
    return run_dir / "cache" / f"apr_latents_{split_name}.pt"


def write_apr_latents(run_dir: Path, split_name: str, split: Split, profile: Profile,
                      latents: dict[str, np.ndarray]) -> Path:
    """Store latents of RUN_DIR/apr.pt over `split` atomically, keyed as apr_latents reads them
    (by rank 0 alone in a process group)."""
    path = cache_path(run_dir, split_name)
    if not distributed.is_primary():
        return path
    key = cache_key(run_dir / "apr.pt", split, profile.image)
    return save_tensors(path, dict({k: torch.from_numpy(v) for k, v in latents.items()}, key=key))
