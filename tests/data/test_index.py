"""`larpose data index`: labels, scene list and intrinsics of a 7Scenes-layout folder."""

import json

import numpy as np
import pytest
from PIL import Image

from larpose.cli import main as cli_main
from larpose.data.sevenscenes import read_split_file
from larpose.data.index import load_split, main
from larpose.data.intrinsics import SEVEN_SCENES, Intrinsics
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import write_pose_txt
from larpose.errors import DatasetFormatError
from larpose.pose import rotmat_to_quat

from .conftest import build_sevenscenes


def test_index_writes_both_splits_of_all_scenes(tiny_sevenscenes):
    root, poses = tiny_sevenscenes
    assert main(root) == root / "labels"
    assert sorted(p.name for p in (root / "labels").iterdir()) == ["test.csv", "train.csv"]
    train, test = load_split(root, "train"), load_split(root, "test")
    assert list(train.img_path) == [
        "chess/seq-01/frame-000000.color.png", "chess/seq-01/frame-000001.color.png",
        "chess/seq-02/frame-000000.color.png", "chess/seq-02/frame-000001.color.png",
        "fire/seq-01/frame-000000.color.png", "fire/seq-01/frame-000001.color.png",
    ]
    assert list(test.img_path) == [
        "chess/seq-03/frame-000000.color.png", "chess/seq-03/frame-000001.color.png",
        "fire/seq-02/frame-000000.color.png", "fire/seq-02/frame-000001.color.png",
    ]
    assert list(train.scene) == ["chess"] * 4 + ["fire"] * 2 and set(train.split) == {"train"}
    assert list(test.seq) == ["seq-03", "seq-03", "seq-02", "seq-02"] and set(test.split) == {"test"}
    for table in (train, test):
        for i, img_path in enumerate(table.img_path):
            np.testing.assert_array_equal(table.t[i], poses[img_path][:3, 3])
            np.testing.assert_allclose(table.q[i], rotmat_to_quat(poses[img_path][:3, :3]), rtol=0, atol=1e-15)
        assert (table.q[:, 0] >= 0).all()
    assert json.loads((root / "scenes.json").read_text()) == {"scenes": ["chess", "fire"]}
    assert Intrinsics.for_dataset(root) == SEVEN_SCENES
    np.testing.assert_array_equal(test.scene_ids(SceneList.for_dataset(root)), [0, 0, 1, 1])


def test_index_keeps_an_existing_scene_list(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    SceneList(("fire", "chess")).write(root / "scenes.json")
    main(root)
    scenes = SceneList.for_dataset(root)
    assert scenes.names == ("fire", "chess")
    train = load_split(root, "train")
    assert list(train.scene) == ["fire"] * 2 + ["chess"] * 4
    np.testing.assert_array_equal(train.scene_ids(scenes), [0, 0, 1, 1, 1, 1])


def test_index_rerun_with_same_labels_is_a_no_op(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    main(root)
    before = (root / "labels" / "train.csv").stat().st_mtime_ns
    assert main(root) == root / "labels"
    assert (root / "labels" / "train.csv").stat().st_mtime_ns == before


def test_index_refuses_to_replace_other_labels_without_overwrite(tiny_sevenscenes):
    root, poses = tiny_sevenscenes
    main(root)
    pose_path = root / "fire/seq-02/frame-000001.pose.txt"
    moved = poses["fire/seq-02/frame-000001.color.png"].copy()
    moved[0, 3] += 1.0
    write_pose_txt(pose_path, moved)
    with pytest.raises(DatasetFormatError, match="--overwrite") as err:
        main(root)
    assert err.value.path == root / "labels"
    assert load_split(root, "test").t[3, 0] == poses["fire/seq-02/frame-000001.color.png"][0, 3]
    main(root, overwrite=True)
    assert load_split(root, "test").t[3, 0] == moved[0, 3]


def test_index_uses_given_intrinsics_for_other_image_sizes(tmp_path):
    root = tmp_path / "small"
    build_sevenscenes(root, size=(32, 24))
    intrinsics = Intrinsics(width=32, height=24, fx=29.25, fy=29.25, cx=16.0, cy=12.0)
    intrinsics.write(root / "intrinsics.json")
    main(root)
    assert Intrinsics.for_dataset(root) == intrinsics
    assert len(load_split(root, "train")) == 6


def test_rejects_missing_intrinsics_for_non_7scenes_sizes(tmp_path):
    root = tmp_path / "small"
    build_sevenscenes(root, size=(32, 24))
    with pytest.raises(DatasetFormatError, match="32x24, not 7Scenes' 640x480") as err:
        main(root)
    assert err.value.path == root / "intrinsics.json"
    assert not (root / "labels").exists() and not (root / "scenes.json").exists()


def test_rejects_image_of_another_size(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    Image.new("RGB", (320, 240)).save(root / "fire/seq-01/frame-000001.color.png")
    with pytest.raises(DatasetFormatError, match="320x240, the intrinsics say 640x480") as err:
        main(root)
    assert err.value.path == root / "fire/seq-01/frame-000001.color.png"


def test_rejects_missing_pose_file_and_writes_nothing(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    (root / "chess/seq-02/frame-000001.pose.txt").unlink()
    with pytest.raises(DatasetFormatError, match="pose file of frame-000001.color.png is missing") as err:
        main(root)
    assert err.value.path == root / "chess/seq-02/frame-000001.pose.txt"
    assert sorted(p.name for p in root.iterdir()) == ["chess", "fire"]


def test_rejects_non_rigid_pose_matrix(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    path = root / "fire/seq-02/frame-000000.pose.txt"
    lines = path.read_text().splitlines()
    lines[0] = " ".join(str(2 * float(v)) for v in lines[0].split()[:3]) + " " + lines[0].split()[3]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetFormatError, match="not a rigid transform") as err:
        main(root)
    assert (err.value.path, err.value.line) == (path, 1)
    assert not (root / "labels").exists()


def test_rejects_split_sequence_without_folder(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    (root / "chess/TrainSplit.txt").write_text("sequence1\n\nsequence4\n")
    with pytest.raises(DatasetFormatError, match="names sequence 4") as err:
        main(root)
    assert (err.value.path, err.value.line) == (root / "chess/TrainSplit.txt", 3)


def test_rejects_sequence_in_both_splits(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    (root / "chess/TestSplit.txt").write_text("sequence3\nsequence2\n")
    with pytest.raises(DatasetFormatError, match="sequence 2 is also in TrainSplit.txt") as err:
        main(root)
    assert (err.value.path, err.value.line) == (root / "chess/TestSplit.txt", 2)


def test_rejects_missing_split_file(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    (root / "fire/TestSplit.txt").unlink()
    with pytest.raises(DatasetFormatError, match="split file is missing") as err:
        main(root)
    assert err.value.path == root / "fire/TestSplit.txt"


def test_rejects_unknown_scene_folder(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    SceneList(("chess",)).write(root / "scenes.json")
    with pytest.raises(DatasetFormatError, match=r"unknown scene folders \['fire'\]") as err:
        main(root)
    assert err.value.path == root / "scenes.json"


def test_rejects_listed_scene_without_folder(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    SceneList(("chess", "fire", "heads")).write(root / "scenes.json")
    with pytest.raises(DatasetFormatError, match="listed scene 'heads'") as err:
        main(root)
    assert err.value.path == root / "heads/TrainSplit.txt"


def test_rejects_missing_labels_with_a_hint(tmp_path):
    with pytest.raises(DatasetFormatError, match="run `larpose data index") as err:
        load_split(tmp_path, "test")
    assert err.value.path == tmp_path / "labels" / "test.csv"
    with pytest.raises(ValueError, match="split must be"):
        load_split(tmp_path, "validation")
    assert len(load_split(tmp_path, "val")) == 0  # optional: absent means empty


def test_val_split_file_is_optional_and_indexed_when_present(tiny_sevenscenes, tmp_path):
    import shutil

    from larpose.data.sevenscenes import write_split_file

    root, _ = tiny_sevenscenes
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    shutil.rmtree(copy / "labels", ignore_errors=True)
    scene = sorted(p for p in copy.iterdir() if (p / "TrainSplit.txt").is_file())[0]
    moved, *kept = read_split_file(scene / "TestSplit.txt")
    write_split_file(scene / "TestSplit.txt", kept)
    write_split_file(scene / "ValSplit.txt", [moved])
    main(copy)
    val = load_split(copy, "val")
    assert len(val) > 0 and set(val.seq.tolist()) == {f"seq-{moved:02d}"} and set(val.split.tolist()) == {"val"}
    assert f"seq-{moved:02d}" not in set(load_split(copy, "test").seq.tolist())
    write_split_file(scene / "ValSplit.txt", [read_split_file(scene / "TrainSplit.txt")[0]])
    with pytest.raises(DatasetFormatError, match="also in TrainSplit.txt"):
        main(copy, overwrite=True)


def test_cli_data_index(tiny_sevenscenes, capsys):
    root, _ = tiny_sevenscenes
    assert cli_main(["data", "index", str(root)]) == 0
    assert capsys.readouterr().out.strip() == str(root / "labels")
    assert len(load_split(root, "test")) == 4
    (root / "fire/seq-02/frame-000000.pose.txt").write_text("1 0 0 0\n0 1 0 nan\n0 0 1 0\n0 0 0 1\n")
    assert cli_main(["data", "index", str(root), "--overwrite"]) == 1
    err = capsys.readouterr().err
    assert f"{root / 'fire/seq-02/frame-000000.pose.txt'}:2: not finite" in err
    assert "Traceback" not in err
