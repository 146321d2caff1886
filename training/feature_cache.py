"""Cached backbone maps of a frozen APR backbone: pay for the frozen part once, not every epoch.

With ``APRStage.backbone == "frozen"`` the ImageNet Lite0 is not trained, so its maps of a
training frame depend only on the frame and its augmentation. RUN_DIR/cache/backbone_train.pt
holds, for `views` augmented versions of every training frame (train transform, seeded by
(seed, view, row) exactly as FrameImages.train_batch with epoch = view), the maps the stage
reads (both branches' for "frozen"; the orientation map alone for "tune_last", whose position map
is computed from it every step), as float16 (V, N, C, h, w). Each epoch picks one view per frame,
so a step costs only what is trained. The key (backbone weights, frames, input config, views,
seed, map names) decides whether a cache is still valid.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.ms_transformer import MSTransformer
from training import distributed
from training.checkpoint import save_tensors
from training.datasets import FrameImages, inference_batches

log = logging.getLogger(__name__)

CACHE_DTYPE = torch.float16
"""Storage type of the cached maps: half the memory; the maps are BN-normalised activations."""


def cache_key(apr: MSTransformer, images: FrameImages, views: int, names: tuple[str, ...]) -> str:
    """sha256 of the backbone weights, the frames, the input config, the view count, the seed and
    the cached maps' names."""
    digest = hashlib.sha256()
    for name, tensor in sorted(apr.backbone.state_dict().items()):
        digest.update(name.encode() + tensor.detach().cpu().contiguous().numpy().tobytes())
    digest.update("\n".join(images.labels.img_path.tolist()).encode())
    digest.update(repr((images.image, views, images.seed, tuple(names))).encode())
    return digest.hexdigest()


@torch.no_grad()
def compute_features(apr: MSTransformer, images: FrameImages, views: int, batch_size: int,
                     names: tuple[str, ...], rows: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """{map name: (views, len(rows), C, h, w) CACHE_DTYPE} for `names`, of the backbone (eval mode,
    stopping after the deepest of them) over augmented frames `rows` (default: all)."""
    apr.backbone.eval()
    rows = np.arange(len(images.labels)) if rows is None else np.asarray(rows)
    out: dict[str, torch.Tensor] = {}
    batches = inference_batches(len(rows), batch_size)
    with tqdm(total=views * len(batches), desc="backbone features", unit="batch", leave=False,
              disable=not distributed.is_primary()) as bar:
        for view in range(views):
            for at in batches:
                maps = apr.backbone.forward_features(images.train_batch(rows[at], epoch=view), names)
                for name, value in maps.items():
                    if name not in out:
                        out[name] = torch.empty((views, len(rows), *value.shape[1:]), dtype=CACHE_DTYPE)
                    out[name][view, at[0]:at[-1] + 1] = value.to(CACHE_DTYPE)
                bar.update()
    return out


def backbone_features(run_dir: Path, apr: MSTransformer, images: FrameImages, views: int,
                      batch_size: int, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """compute_features, cached in RUN_DIR/cache/backbone_train.pt (recomputed when the key differs;
    in a process group each rank computes a block of the frames, distributed.map_rows, and rank 0
    writes the cache)."""
    path = Path(run_dir) / "cache" / "backbone_train.pt"
    key = cache_key(apr, images, views, names)
    if path.is_file():
        cached = torch.load(path, map_location="cpu", weights_only=True)
        if cached.get("key") == key:
            log.info("backbone features: using %s", path)
            return cached["maps"]
        del cached
    maps = distributed.map_rows(
        len(images.labels), lambda rows: compute_features(apr, images, views, batch_size, names, rows),
        path.parent / "backbone_train.blocks", axis=1)
    if distributed.is_primary():  # after map_rows: every rank has read the stale cache, if any
        save_tensors(path, {"key": key, "maps": maps})
    return maps


def epoch_views(seed: int, epoch: int, n: int, views: int) -> np.ndarray:
    """(n,) the cached view each frame shows in one epoch (seeded by (seed, epoch))."""
    return np.random.default_rng([seed, epoch, 11]).integers(views, size=n)


def batch_maps(maps: dict[str, torch.Tensor], view_of_row: np.ndarray, rows: np.ndarray) -> dict[str, torch.Tensor]:
    """{name: (B, C, h, w) float32} of the chosen view of each row."""
    v, r = torch.from_numpy(view_of_row[rows]), torch.from_numpy(np.asarray(rows))
    return {name: value[v, r].float() for name, value in maps.items()}
