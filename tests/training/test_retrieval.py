"""Baselines: chance, retrieval by a global descriptor, the oracle nearest view."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from larpose.data.coverage import NEAREST_SCALE  # noqa: E402
from larpose.metrics import BASELINES  # noqa: E402
from larpose.pose import orientation_error_deg, position_error_m  # noqa: E402
from training.datasets import load_dataset  # noqa: E402
from training.retrieval import (  # noqa: E402
    GlobalDescriptor,
    RetrievalConfig,
    baseline_poses,
    chance_poses,
    gem,
    retrieval_poses,
)


def test_gem_between_mean_and_max():
    x = torch.tensor([[[[1.0, 3.0]]]])
    assert gem(x, 1.0).item() == pytest.approx(2.0)
    assert 2.0 < gem(x, 3.0).item() < 3.0
    assert gem(x, 50.0).item() == pytest.approx(3.0, rel=0.05)


def test_a_training_image_retrieves_itself_and_baselines_are_consistent(tiny_dataset, tmp_path):
    _, train, test = load_dataset(tiny_dataset)
    describe = GlobalDescriptor(RetrievalConfig(resize=48, top_k=3))
    database = describe(tiny_dataset, train.labels.img_path)
    np.testing.assert_allclose(np.linalg.norm(database, axis=1), 1.0, rtol=1e-5)
    found = retrieval_poses(database, database, train, top_k=3)
    np.testing.assert_allclose(found["retrieval_top1"], train.poses, atol=1e-6)

    out = baseline_poses(tmp_path, tiny_dataset, "test", test, train, test.scene_ids, RetrievalConfig(resize=48))
    assert set(out) == set(BASELINES) and all(v.shape == (len(test), 7) for v in out.values())
    assert (tmp_path / "cache" / "retrieval_test.pt").is_file()
    # the oracle is the best training view by its cost: no retrieved view of the true scene beats it
    def cost(pose):
        return np.maximum(position_error_m(pose[:, :3], test.labels.t) / NEAREST_SCALE[0],
                          orientation_error_deg(pose[:, 3:], test.labels.q) / NEAREST_SCALE[1])
    retrieved_row = np.abs(out["retrieval_top1"][:, None] - train.poses[None]).sum(-1).argmin(1)
    same_scene = train.scene_ids[retrieved_row] == test.scene_ids
    assert same_scene.any()
    assert np.all(cost(out["oracle"])[same_scene] <= cost(out["retrieval_top1"])[same_scene] + 1e-9)
    assert np.all(cost(out["oracle"]) <= cost(out["chance"]) + 1e-9)


def test_chance_uses_the_estimated_scene():
    from training.datasets import Split
    from larpose.data.labels_csv import LabelTable
    from larpose.data.scene_list import SceneList

    q = np.tile([1.0, 0, 0, 0], (4, 1))
    labels = LabelTable(scene=["a", "a", "b", "b"], split=["train"] * 4, seq=["seq-01"] * 4,
                        img_path=[f"x{i}.png" for i in range(4)],
                        t=np.array([[0, 0, 0], [2, 0, 0], [10, 0, 0], [12, 0, 0]], dtype=float), q=q)
    train = Split.of(labels, SceneList(("a", "b")))
    poses = chance_poses(np.array([1, 0]), train)
    np.testing.assert_allclose(poses[:, :3], [[11, 0, 0], [1, 0, 0]])
    np.testing.assert_allclose(poses[:, 3:], [[1, 0, 0, 0]] * 2, atol=1e-12)
