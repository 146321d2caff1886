"""Training data: the frames of a split as batches of network inputs, and epoch batch orders.

Images are decoded in the main process (a 320x240 PNG takes about a millisecond, far below a
training step on CPU). Every augmentation draws from a generator seeded by (seed, epoch, row),
so a run is reproducible and a resumed run sees the same augmentations as an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from larpose.data.index import load_split
from larpose.data.labels_csv import LabelTable
from larpose.data.scene_list import SceneList
from larpose.data.subsets import sample_subset
from training.transforms import ImageConfig, load_rgb, test_transform, train_transform


@dataclass(frozen=True)
class Split:
    """One split of a dataset: its labels, scene ids (N,) int64 and poses (N, 7) float32."""

    labels: LabelTable
    scene_ids: np.ndarray
    poses: np.ndarray

    @classmethod
    def of(cls, labels: LabelTable, scene_list: SceneList) -> Split:
        poses = np.concatenate([labels.t, labels.q], axis=-1).astype(np.float32)
        return cls(labels, labels.scene_ids(scene_list), poses)

    def __len__(self) -> int:
        return len(self.labels)


def load_dataset(data_dir: str | Path, subset: float | None = None, seed: int = 0,
                 with_val: bool = False) -> tuple[SceneList | Split, ...]:
    """(scene list, train split, test split), or (scene list, train, val, test) with `with_val`
    (val is empty for a dataset without one); `subset` keeps that fraction of each scene's train frames."""
    scene_list = SceneList.for_dataset(data_dir)
    train = load_split(data_dir, "train")
    if subset is not None:
        train = sample_subset(train, subset, seed)
    held_out = ("val", "test") if with_val else ("test",)
    return (scene_list, Split.of(train, scene_list), *(Split.of(load_split(data_dir, s), scene_list) for s in held_out))


def sample_seed(seed: int, epoch: int, row: int) -> int:
    """A 64-bit seed for one sample's augmentation."""
    return int(np.random.SeedSequence([seed, epoch, row]).generate_state(1, dtype=np.uint64)[0])


class FrameImages:
    """Network inputs of the frames of `labels` (rows index the label table)."""

    def __init__(self, data_dir: str | Path, labels: LabelTable, image: ImageConfig, seed: int = 0):
        self.data_dir = Path(data_dir)
        self.labels = labels
        self.image = image
        self.seed = seed

    def test_batch(self, rows: np.ndarray) -> torch.Tensor:
        """(B, 3, crop, crop) with the deterministic test transform."""
        return torch.stack([test_transform(load_rgb(self.data_dir / self.labels.img_path[r]), self.image) for r in rows])

    def train_batch(self, rows: np.ndarray, epoch: int, salt: int = 0) -> torch.Tensor:
        """(B, 3, crop, crop) with the augmenting train transform, seeded by (seed + salt, epoch, row)."""
        out = []
        for r in rows:
            g = torch.Generator().manual_seed(sample_seed(self.seed + salt, epoch, int(r)))
            out.append(train_transform(load_rgb(self.data_dir / self.labels.img_path[r]), self.image, g))
        return torch.stack(out)


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, max_steps: int | None = None,
                  shuffle: bool = True) -> list[np.ndarray]:
    """Index batches of one epoch over n samples: a seeded permutation (or 0..n-1), cut into batches;
    a trailing batch of one sample is dropped (batch norm needs two), `max_steps` caps the count."""
    order = np.random.default_rng([seed, epoch]).permutation(n) if shuffle else np.arange(n)
    batches = [order[i:i + batch_size] for i in range(0, n, batch_size)]
    if batches and len(batches[-1]) < 2:
        batches.pop()
    return batches[:max_steps] if max_steps is not None else batches


def inference_batches(n: int, batch_size: int) -> list[np.ndarray]:
    """0..n-1 in order, cut into batches (the last may be short)."""
    return [np.arange(i, min(i + batch_size, n)) for i in range(0, n, batch_size)]
