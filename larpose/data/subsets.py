"""k% training subsets, sampled per scene without replacement.

The reference ``generate_subset.py`` draws ``np.random.choice(idx, size=int(p * n))`` per scene,
i.e. WITH replacement, so its "30 %" file holds only 6,728 distinct images of 7,800 rows
(research notes §3.5.4). Here each scene keeps exactly round(fraction * n_scene) distinct frames.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from larpose.data.labels_csv import LabelTable


def subset_size(fraction: float, n: int) -> int:
    """round(fraction * n), halves rounded up, at least 1 (for n >= 1)."""
    return max(1, min(n, math.floor(fraction * n + 0.5)))


def sample_subset(labels: LabelTable, fraction: float, seed: int) -> LabelTable:
    """A seeded subset keeping `fraction` of each scene's rows, distinct rows, original order.

    Each scene draws from its own generator seeded by (seed, crc32 of the scene name), so a
    scene's subset does not depend on the other scenes in the table, and for one seed the
    subsets are nested: the 30 % rows of a scene are among its 50 % rows.
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    keep = []
    for name in np.unique(labels.scene):
        rows = np.flatnonzero(labels.scene == name)
        rng = np.random.default_rng([seed, zlib.crc32(str(name).encode("utf-8"))])
        keep.append(rows[rng.permutation(len(rows))[: subset_size(fraction, len(rows))]])
    return labels.select(np.sort(np.concatenate(keep)) if keep else np.array([], dtype=np.int64))
