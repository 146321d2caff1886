"""Cambridge Landmarks dataset_train.txt / dataset_test.txt."""

import numpy as np
import pytest

from larpose.data.cambridge import read_cambridge
from larpose.data.labels_csv import LabelTable
from larpose.errors import DatasetFormatError

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
ROWS = (
    "seq8/frame00001.png 33.175974 -22.801465 1.445929 0.721892 0.624014 0.169282 -0.246619\n"
    "seq8/frame00002.png 33.112000 -22.780000 1.450000 -0.722000 -0.624000 -0.169000 0.247000\n"
    "\n"
    "seq1/frame00010.png -12.5 4.25 0.0 1.0 0.0 0.0 0.0\n"
)


def write_file(tmp_path, name="dataset_train.txt", text=HEADER + ROWS, scene="KingsCollege"):
    path = tmp_path / scene / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_reads_three_header_lines_then_rows(tmp_path):
    table = read_cambridge(write_file(tmp_path))
    assert len(table) == 3
    assert set(table.scene) == {"KingsCollege"} and set(table.split) == {"train"}
    assert list(table.seq) == ["seq8", "seq8", "seq1"]
    assert list(table.img_path) == [
        "KingsCollege/seq8/frame00001.png", "KingsCollege/seq8/frame00002.png", "KingsCollege/seq1/frame00010.png",
    ]
    np.testing.assert_array_equal(table.t[0], [33.175974, -22.801465, 1.445929])
    np.testing.assert_array_equal(table.t[2], [-12.5, 4.25, 0.0])
    np.testing.assert_allclose(table.q[0], [0.721892, 0.624014, 0.169282, -0.246619], rtol=0, atol=1e-6)
    # w first as given; a negative w is flipped to the same rotation with w >= 0.
    given = np.array([-0.722, -0.624, -0.169, 0.247])
    np.testing.assert_allclose(table.q[1], -given / np.linalg.norm(given), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(table.q[2], [1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(table.source_lines, [4, 5, 7])


def test_scene_and_split_arguments_and_csv_round_trip(tmp_path):
    path = write_file(tmp_path, name="labels.txt")
    table = read_cambridge(path, scene="ShopFacade", split="test")
    assert set(table.scene) == {"ShopFacade"} and set(table.split) == {"test"}
    assert table.img_path[0] == "ShopFacade/seq8/frame00001.png"
    back = LabelTable.read(table.write(tmp_path / "test.csv"))
    np.testing.assert_array_equal(back.t, table.t)
    np.testing.assert_array_equal(back.q, table.q)
    assert read_cambridge(write_file(tmp_path, name="dataset_test.txt")).split[0] == "test"


def test_rejects_unknown_split_name(tmp_path):
    with pytest.raises(DatasetFormatError, match="cannot tell the split"):
        read_cambridge(write_file(tmp_path, name="labels.txt"))


def test_rejects_missing_header(tmp_path):
    with pytest.raises(DatasetFormatError, match="3 header lines") as err:
        read_cambridge(write_file(tmp_path, text=ROWS))
    assert err.value.line == 2


def test_rejects_wrong_number_of_fields(tmp_path):
    text = HEADER + ROWS + "seq1/frame00011.png 1 2 3 1 0 0\n"
    with pytest.raises(DatasetFormatError, match="8 fields"):
        read_cambridge(write_file(tmp_path, text=text))
    with pytest.raises(DatasetFormatError) as err:
        read_cambridge(write_file(tmp_path, text=text))
    assert err.value.line == 8


def test_rejects_nan_and_non_numbers(tmp_path):
    with pytest.raises(DatasetFormatError, match="non-finite") as err:
        read_cambridge(write_file(tmp_path, text=HEADER + "seq1/a.png 1 nan 3 1 0 0 0\n"))
    assert err.value.line == 4
    with pytest.raises(DatasetFormatError, match="not a number") as err:
        read_cambridge(write_file(tmp_path, text=HEADER + ROWS + "seq1/a.png 1 2 3 one 0 0 0\n"))
    assert err.value.line == 8


def test_rejects_non_unit_quaternion(tmp_path):
    with pytest.raises(DatasetFormatError, match="not a rotation") as err:
        read_cambridge(write_file(tmp_path, text=HEADER + ROWS + "seq1/a.png 1 2 3 0.5 0.5 0 0\n"))
    assert err.value.line == 8


def test_rejects_missing_file(tmp_path):
    with pytest.raises(DatasetFormatError, match="missing") as err:
        read_cambridge(tmp_path / "OldHospital" / "dataset_test.txt")
    assert err.value.path == tmp_path / "OldHospital" / "dataset_test.txt"
