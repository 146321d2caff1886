"""7Scenes files: pose .txt, split files, depth PNGs, frame listing."""

import numpy as np
import pytest
from PIL import Image

from larpose.data.sevenscenes import (
    list_frames,
    list_scenes,
    read_depth_png,
    read_pose_txt,
    read_split_file,
    write_depth_png,
)
from larpose.errors import DatasetFormatError
from larpose.pose import normalize_quat, pose_to_matrix

GOOD_POSE = "1 0 0 0.5\n0 1 0 -0.25\n0 0 1 2\n0 0 0 1\n"


def seven_scenes_text(world_from_cam: np.ndarray) -> str:
    """The original files' formatting: %.7e with 3-digit exponents, tab separated, trailing tab."""
    def fmt(v):
        mantissa, exponent = f"{v:.7e}".split("e")
        return f"{mantissa}e{exponent[0]}{int(exponent[1:]):03d}"
    return "".join("\t".join(fmt(v) for v in row) + "\t\n" for row in world_from_cam)


def test_reads_the_original_7scenes_formatting(tmp_path, rng):
    world_from_cam = pose_to_matrix(rng.normal(size=3), normalize_quat(rng.normal(size=4)))
    path = tmp_path / "frame-000000.pose.txt"
    path.write_text(seven_scenes_text(world_from_cam).replace("\n", "\r\n"))
    assert "e-001" in path.read_text() or "e+000" in path.read_text()
    np.testing.assert_allclose(read_pose_txt(path), world_from_cam, rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    ("text", "message", "line"),
    [
        ("1 0 0 0.5\n0 1 0 -0.25\n0 0 1 2\n", "expected 4 lines, got 3", 3),
        (GOOD_POSE + "0 0 0 1\n", "expected 4 lines, got 5", 5),
        ("1 0 0 0.5\n0 1 0 -0.25 7\n0 0 1 2\n0 0 0 1\n", "expected 4 numbers, got 5", 2),
        ("1 0 0 0.5\n0 1 0 -0.25\n0 0 1 nan\n0 0 0 1\n", "not finite", 3),
        ("1 0 0 0.5\n0 1 0 -0.25\n0 0 1 2m\n0 0 0 1\n", "not a number", 3),
        ("1 0 0 0.5\n0 1 0 -0.25\n0 0 1 2\n0 0 1 1\n", "bottom row", 4),
        ("1 0.1 0 0.5\n0 1 0 -0.25\n0 0 1 2\n0 0 0 1\n", "not a rigid transform", 1),
        ("-1 0 0 0.5\n0 1 0 -0.25\n0 0 1 2\n0 0 0 1\n", "not a rigid transform", 1),
    ],
)
def test_rejects_malformed_pose_file(tmp_path, text, message, line):
    path = tmp_path / "frame-000000.pose.txt"
    path.write_text(text)
    with pytest.raises(DatasetFormatError, match=message) as err:
        read_pose_txt(path)
    assert (err.value.path, err.value.line) == (path, line)


def test_split_file_lines(tmp_path):
    path = tmp_path / "TrainSplit.txt"
    path.write_text("sequence1\r\nsequence2\r\n\r\nsequence10\r\n")
    assert read_split_file(path) == [1, 2, 10]


@pytest.mark.parametrize(
    ("text", "message", "line"),
    [("sequence1\nseq-02\n", "expected 'sequenceN'", 2), ("sequence1\n\nsequence1\n", "listed again", 3)],
)
def test_rejects_malformed_split_file(tmp_path, text, message, line):
    path = tmp_path / "TestSplit.txt"
    path.write_text(text)
    with pytest.raises(DatasetFormatError, match=message) as err:
        read_split_file(path)
    assert (err.value.path, err.value.line) == (path, line)


def test_depth_png_invalid_values_read_as_zero(tmp_path):
    raw = np.array([[0, 1, 1500], [65534, 65535, 42]], dtype=np.uint16)
    path = tmp_path / "frame-000000.depth.png"
    Image.fromarray(raw).save(path)
    expected = np.float32([[0, 0.001, 1.5], [65.534, 0, 0.042]])
    np.testing.assert_allclose(read_depth_png(path), expected, rtol=1e-7, atol=0)
    write_depth_png(tmp_path / "again.png", read_depth_png(path))
    with Image.open(tmp_path / "again.png") as image:
        assert image.mode == "I;16"
        np.testing.assert_array_equal(np.asarray(image), np.where(raw == 65535, 0, raw))


def test_rejects_8_bit_depth_png(tmp_path):
    path = tmp_path / "frame-000000.depth.png"
    Image.new("L", (4, 3)).save(path)
    with pytest.raises(DatasetFormatError, match="not a 16-bit") as err:
        read_depth_png(path)
    assert err.value.path == path


def test_list_frames_and_scenes(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    (root / "labels").mkdir()
    assert list_scenes(root) == ["chess", "fire"]
    frames = list_frames(root, "chess", "train")
    assert [(f.seq, f.frame_index) for f in frames] == [("seq-01", 0), ("seq-01", 1), ("seq-02", 0), ("seq-02", 1)]
    last = frames[-1]
    assert last.img_path == "chess/seq-02/frame-000001.color.png" and last.split == "train"
    assert last.pose_path == root / "chess/seq-02/frame-000001.pose.txt"
    assert last.depth_path == root / "chess/seq-02/frame-000001.depth.png"


def test_rejects_sequence_without_frames(tiny_sevenscenes):
    root, _ = tiny_sevenscenes
    (root / "fire/seq-03").mkdir()
    (root / "fire/TestSplit.txt").write_text("sequence2\nsequence3\n")
    with pytest.raises(DatasetFormatError, match="has no frame-") as err:
        list_frames(root, "fire", "test")
    assert (err.value.path, err.value.line) == (root / "fire/TestSplit.txt", 2)
