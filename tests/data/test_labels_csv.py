"""The reference CSV labels: exact round trips, conventions and every class of bad row."""

import numpy as np
import pytest

from larpose.data.labels_csv import COLUMNS, LabelTable
from larpose.data.scene_list import SceneList
from larpose.errors import DatasetFormatError

HEADER = ",".join(COLUMNS)
# A real row of the reference 7Scenes labels (research notes §4.1).
REAL_ROW = ("chess,test,seq-03,chess/seq-03/frame-000000.color.png,"
            "-0.0513658,-0.7848635,-0.7011287,0.9823382,-0.1831518,0.0323652,-0.0204851")
FIRE_ROW = "fire,test,seq-04,fire/seq-04/frame-000010.color.png,0.5,-0.25,1.0,0.0,0.0,-1.0,0.0"


def write_csv(tmp_path, *rows, header=HEADER):
    path = tmp_path / "labels.csv"
    path.write_text("\n".join((header,) + rows) + "\n")
    return path


def test_reads_a_real_7scenes_row(tmp_path):
    table = LabelTable.read(write_csv(tmp_path, REAL_ROW))
    assert len(table) == 1
    assert (table.scene[0], table.split[0], table.seq[0]) == ("chess", "test", "seq-03")
    assert table.img_path[0] == "chess/seq-03/frame-000000.color.png"
    np.testing.assert_array_equal(table.t, [[-0.0513658, -0.7848635, -0.7011287]])
    # The file's quaternion has norm 1 - 8e-8; reading normalises it and changes nothing else.
    np.testing.assert_allclose(table.q, [[0.9823382, -0.1831518, 0.0323652, -0.0204851]], rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(table.q, axis=1), 1.0, rtol=0, atol=1e-15)


def test_round_trip_of_real_rows_is_stable(tmp_path):
    first = LabelTable.read(write_csv(tmp_path, REAL_ROW, FIRE_ROW))
    again = LabelTable.read(first.write(tmp_path / "out" / "test.csv"))
    for name in ("scene", "split", "seq", "img_path"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    np.testing.assert_array_equal(again.t, first.t)
    np.testing.assert_array_equal(again.q, first.q)
    lines = (tmp_path / "out" / "test.csv").read_text().splitlines()
    assert lines[0] == HEADER
    assert lines[2] == "fire,test,seq-04,fire/seq-04/frame-000010.color.png,0.5,-0.25,1.0,0.0,0.0,-1.0,0.0"
    assert again.to_csv() == first.to_csv()


def test_convention_q1_is_w_and_w_is_made_non_negative(tmp_path):
    row = "chess,train,seq-01,chess/seq-01/frame-000000.color.png,0,0,0,-0.6,0.8,0,0"
    table = LabelTable.read(write_csv(tmp_path, row))
    np.testing.assert_allclose(table.q, [[0.6, -0.8, 0.0, 0.0]], rtol=0, atol=1e-15)


def test_select_and_scene_ids_keep_the_source_lines(tmp_path):
    table = LabelTable.read(write_csv(tmp_path, REAL_ROW, "", FIRE_ROW, REAL_ROW))
    np.testing.assert_array_equal(table.source_lines, [2, 4, 5])
    picked = table.select(np.array([False, True, True]))
    assert list(picked.scene) == ["fire", "chess"]
    np.testing.assert_array_equal(picked.source_lines, [4, 5])
    np.testing.assert_array_equal(table.select([2, 0]).source_lines, [5, 2])
    np.testing.assert_array_equal(table.scene_ids(SceneList(("fire", "chess"))), [1, 0, 1])
    assert len(table.select(np.array([], dtype=np.int64))) == 0


def test_rejects_unknown_scene_with_its_line(tmp_path):
    table = LabelTable.read(write_csv(tmp_path, REAL_ROW, FIRE_ROW))
    with pytest.raises(DatasetFormatError, match=r"scene 'fire' is not in the scene list") as err:
        table.scene_ids(SceneList(("chess", "heads")))
    assert (err.value.path, err.value.line) == (tmp_path / "labels.csv", 3)


def test_rejects_wrong_column_header(tmp_path):
    path = write_csv(tmp_path, REAL_ROW, header="scene,split,seq,img_path,x1,x2,x3,q1,q2,q3,q4")
    with pytest.raises(DatasetFormatError, match="header must be") as err:
        LabelTable.read(path)
    assert err.value.line == 1


def test_rejects_wrong_number_of_fields(tmp_path):
    with pytest.raises(DatasetFormatError, match="expected 11 fields, got 10") as err:
        LabelTable.read(write_csv(tmp_path, REAL_ROW, REAL_ROW.rsplit(",", 1)[0]))
    assert err.value.line == 3


@pytest.mark.parametrize(("value", "message"), [("nan", "not finite"), ("inf", "not finite"), ("0.1x", "not a number")])
def test_rejects_bad_number(tmp_path, value, message):
    row = REAL_ROW.replace("-0.7848635", value)
    with pytest.raises(DatasetFormatError, match=message) as err:
        LabelTable.read(write_csv(tmp_path, FIRE_ROW, FIRE_ROW, row))
    assert err.value.line == 4


def test_rejects_non_unit_quaternion(tmp_path):
    row = REAL_ROW.replace("0.9823382", "0.5")
    with pytest.raises(DatasetFormatError, match="not a rotation") as err:
        LabelTable.read(write_csv(tmp_path, row))
    assert err.value.line == 2


def test_rejects_unknown_split_and_empty_fields(tmp_path):
    with pytest.raises(DatasetFormatError, match="split must be one of") as err:
        LabelTable.read(write_csv(tmp_path, REAL_ROW.replace(",test,", ",validation,")))
    assert err.value.line == 2
    with pytest.raises(DatasetFormatError, match="scene is empty") as err:
        LabelTable.read(write_csv(tmp_path, REAL_ROW, REAL_ROW[len("chess"):]))
    assert err.value.line == 3


def test_rejects_missing_file(tmp_path):
    with pytest.raises(DatasetFormatError, match="label file is missing") as err:
        LabelTable.read(tmp_path / "none.csv")
    assert err.value.path == tmp_path / "none.csv"


def test_rejects_inconsistent_arrays_in_memory():
    with pytest.raises(ValueError, match=r"t must be \(1, 3\)"):
        LabelTable(scene=["a"], split=["train"], seq=["s"], img_path=["p"], t=np.zeros((2, 3)), q=[[1, 0, 0, 0]])
