"""`larpose data combine`: a base dataset with the training walks of others added."""

import json

import numpy as np
import pytest

from larpose.cli import main as cli_main
from larpose.data.combine import main
from larpose.data.index import load_split
from larpose.data.index import main as index
from larpose.data.sevenscenes import read_split_file
from larpose.errors import DatasetFormatError

from .conftest import build_sevenscenes


@pytest.fixture
def base_and_extra(tmp_path):
    base, extra = tmp_path / "base", tmp_path / "extra"
    base_poses = build_sevenscenes(base, seed=1)
    extra_poses = build_sevenscenes(extra, layout={"fire": ([1, 2], [3]), "chess": ([4], [5])}, seed=2)
    index(base)
    index(extra)
    return base, extra, base_poses, extra_poses


def test_combine_appends_the_extra_training_walks_and_keeps_the_base_test_walks(base_and_extra, tmp_path):
    base, extra, base_poses, extra_poses = base_and_extra
    out = tmp_path / "combined"
    assert cli_main(["data", "combine", str(base), str(extra), "--out", str(out)]) == 0
    # chess: base train 1, 2 and extra train 4 -> 1, 2, 3; base test 3 -> 4. fire: base train 1 and extra
    # train 1, 2 -> 1, 2, 3; base test 2 -> 4.
    assert read_split_file(out / "chess" / "TrainSplit.txt") == [1, 2, 3]
    assert read_split_file(out / "chess" / "TestSplit.txt") == [4]
    assert read_split_file(out / "fire" / "TrainSplit.txt") == [1, 2, 3]
    assert not (out / "fire" / "ValSplit.txt").exists()
    train, test = load_split(out, "train"), load_split(out, "test")
    expected_train = {
        "chess/seq-01": base_poses, "chess/seq-02": base_poses, "chess/seq-03": extra_poses,
        "fire/seq-01": base_poses, "fire/seq-02": extra_poses, "fire/seq-03": extra_poses,
    }
    source_seq = {"chess/seq-03": "chess/seq-04", "fire/seq-02": "fire/seq-01", "fire/seq-03": "fire/seq-02"}
    for i, img_path in enumerate(train.img_path):
        seq, name = img_path.rsplit("/", 1)
        world_from_cam = expected_train[seq][f"{source_seq.get(seq, seq)}/{name}"]
        np.testing.assert_array_equal(train.t[i], world_from_cam[:3, 3])
    base_test = load_split(base, "test")
    np.testing.assert_array_equal(test.t, base_test.t)
    assert list(test.seq) == ["seq-04"] * 4
    assert json.loads((out / "scenes.json").read_text()) == json.loads((base / "scenes.json").read_text())


def test_combine_refuses_other_scenes_and_leaves_nothing_behind(base_and_extra, tmp_path):
    base, _, _, _ = base_and_extra
    other = tmp_path / "other"
    build_sevenscenes(other, layout={"fire": ([1], [2]), "heads": ([1], [2])})
    index(other)
    out = tmp_path / "combined"
    with pytest.raises(DatasetFormatError, match="scenes differ"):
        main(base, [other], out)
    assert not out.exists()
    assert cli_main(["data", "combine", str(base), str(other), "--out", str(out)]) == 1
