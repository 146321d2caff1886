"""The stable scene list DIR/scenes.json."""

import json

import numpy as np
import pytest

from larpose.data.labels_csv import LabelTable
from larpose.data.scene_list import SceneList
from larpose.errors import DatasetFormatError


def test_ids_are_positions_in_the_stored_list(tmp_path):
    SceneList(("shelf", "aisle")).write(tmp_path / "scenes.json")
    scenes = SceneList.for_dataset(tmp_path)
    assert scenes.names == ("shelf", "aisle") and len(scenes) == 2
    assert (scenes.id_of("shelf"), scenes.id_of("aisle")) == (0, 1)
    assert "aisle" in scenes and "chess" not in scenes
    assert scenes.source == tmp_path / "scenes.json"
    assert json.loads((tmp_path / "scenes.json").read_text()) == {"scenes": ["shelf", "aisle"]}
    with pytest.raises(KeyError, match="unknown scene 'chess'"):
        scenes.id_of("chess")


def test_regression_scene_ids_do_not_depend_on_which_scenes_a_csv_holds():
    # The reference recomputes ids as np.unique over each CSV, so a fire-only test file gets id 0.
    fire_only = LabelTable(scene=["fire", "fire"], split=["test"] * 2, seq=["seq-03"] * 2,
                           img_path=["a", "b"], t=np.zeros((2, 3)), q=[[1.0, 0, 0, 0]] * 2)
    seven = SceneList(("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs"))
    np.testing.assert_array_equal(fire_only.scene_ids(seven), [1, 1])


@pytest.mark.parametrize(
    ("text", "message", "line"),
    [
        ('{"scenes": ["a", "b", "a"]}', "listed twice", None),
        ('{"scenes": ["a",\n "b",,]}', "invalid JSON", 2),
        ('{"names": ["a"]}', "no other keys", None),
        ('{"scenes": ["a", 3]}', "list of strings", None),
        ('{"scenes": []}', "empty", None),
        ('{"scenes": ["a,b"]}', "contains", None),
    ],
)
def test_rejects_bad_scene_list(tmp_path, text, message, line):
    (tmp_path / "scenes.json").write_text(text)
    with pytest.raises(DatasetFormatError, match=message) as err:
        SceneList.for_dataset(tmp_path)
    assert (err.value.path, err.value.line) == (tmp_path / "scenes.json", line)


def test_rejects_missing_scene_list(tmp_path):
    with pytest.raises(DatasetFormatError, match="missing"):
        SceneList.for_dataset(tmp_path)
