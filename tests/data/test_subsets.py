"""k% subsets: per scene, without replacement, seeded."""

import numpy as np
import pytest

from larpose.data.labels_csv import LabelTable
from larpose.data.subsets import sample_subset, subset_size

SCENE_SIZES = {"chess": 40, "fire": 20, "heads": 7, "stairs": 1}


def make_table() -> LabelTable:
    scenes = [s for s, n in SCENE_SIZES.items() for _ in range(n)]
    # Interleave scenes so "order kept" is a real check.
    order = np.argsort(np.arange(len(scenes)) % 5, kind="stable")
    scenes = [scenes[i] for i in order]
    n = len(scenes)
    return LabelTable(scene=scenes, split=["train"] * n, seq=["seq-01"] * n,
                      img_path=[f"{s}/seq-01/frame-{i:06d}.color.png" for i, s in enumerate(scenes)],
                      t=np.arange(3 * n, dtype=float).reshape(n, 3), q=np.tile([1.0, 0, 0, 0], (n, 1)))


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.7])
def test_regression_subset_has_no_duplicates_and_exact_per_scene_counts(fraction):
    # The reference sampled with replacement: its "30 %" file has 6,728 distinct of 7,800 rows.
    table = make_table()
    subset = sample_subset(table, fraction, seed=0)
    assert len(set(subset.img_path)) == len(subset)
    counts = {s: int((subset.scene == s).sum()) for s in SCENE_SIZES}
    assert counts == {s: subset_size(fraction, n) for s, n in SCENE_SIZES.items()}
    expected = {0.3: {"chess": 12, "fire": 6, "heads": 2, "stairs": 1},
                0.5: {"chess": 20, "fire": 10, "heads": 4, "stairs": 1},
                0.7: {"chess": 28, "fire": 14, "heads": 5, "stairs": 1}}[fraction]
    assert counts == expected


def test_subset_keeps_order_and_rows():
    table = make_table()
    subset = sample_subset(table, 0.5, seed=3)
    positions = [list(table.img_path).index(p) for p in subset.img_path]
    assert positions == sorted(positions)
    np.testing.assert_array_equal(subset.t, table.t[positions])


def test_subset_is_seeded_nested_and_independent_of_other_scenes():
    table = make_table()
    a, b = sample_subset(table, 0.3, seed=1), sample_subset(table, 0.3, seed=1)
    np.testing.assert_array_equal(a.img_path, b.img_path)
    assert list(sample_subset(table, 0.3, seed=2).img_path) != list(a.img_path)
    assert set(a.img_path) <= set(sample_subset(table, 0.7, seed=1).img_path)
    chess_only = table.select(table.scene == "chess")
    np.testing.assert_array_equal(sample_subset(chess_only, 0.3, seed=1).img_path, a.img_path[a.scene == "chess"])
    np.testing.assert_array_equal(sample_subset(table, 1.0, seed=5).img_path, table.img_path)


@pytest.mark.parametrize("fraction", [0.0, -0.1, 1.5])
def test_rejects_fraction_outside_0_1(fraction):
    with pytest.raises(ValueError, match="fraction"):
        sample_subset(make_table(), fraction, seed=0)
