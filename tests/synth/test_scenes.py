import numpy as np
import pytest

from larpose.synth.scenes import FACES, SCENES, Box, Scene, get_scene
from larpose.synth.textures import Noise, Products
from larpose.synth.trajectories import ground_height


def test_seven_room_sized_scenes_in_a_stable_order():
    assert list(SCENES) == ["aisle", "checkout", "stockroom", "cafe", "entrance", "pharmacy", "stairs"]
    for name in SCENES:
        scene = get_scene(name)
        assert scene.name == name
        x, y, z = scene.size
        assert 3.0 <= x <= 8.0 and 3.0 <= y <= 8.0 and 2.5 <= z <= 5.0
        assert len(scene.boxes) >= 5  # furniture that occludes


def test_aisle_repeats_product_facings_along_its_shelves():
    scene = get_scene("aisle")
    rows = [(b, scene.textures[b.face_texture("+y")]) for b in scene.boxes
            if isinstance(scene.textures[b.face_texture("+y")], Products)]
    assert len(rows) == 4
    for box, spec in rows:
        tile_m = spec.width_px * spec.texel_m
        assert (box.hi[0] - box.lo[0]) / tile_m >= 3  # each tile of facings shows at least 3 times


def test_stairs_floor_height_follows_identical_steps():
    scene = get_scene("stairs")
    steps = [b for b in scene.boxes if b.walkable and b.hi[1] - b.lo[1] < 0.5]
    assert len(steps) == 9
    assert len({(b.face_texture("+z"), b.face_texture("-y")) for b in steps}) == 1
    xy = np.array([[2.0, 1.0], [2.0, 2.15], [2.0, 2.45], [2.0, 4.55], [2.0, 6.0], [0.5, 3.0]])
    np.testing.assert_allclose(ground_height(scene, xy), [0.0, 0.18, 0.36, 1.62, 1.8, 0.0])


def test_rejects_empty_box_unknown_face_and_undefined_texture():
    with pytest.raises(ValueError, match="lo < hi"):
        Box((0, 0, 0), (0, 1, 1), "t")
    with pytest.raises(ValueError, match="unknown face"):
        Box((0, 0, 0), (1, 1, 1), "t", faces=(("front", "t"),))
    room = tuple((f, "wall") for f in FACES)
    with pytest.raises(ValueError, match="undefined textures"):
        Scene("s", (3, 3, 3), room, (Box((0, 0, 0), (1, 1, 1), "missing"),), {"wall": Noise((1, 1, 1), 0.01)}, (1, 1, 2))
    with pytest.raises(ValueError, match="leaves the room"):
        Scene("s", (3, 3, 3), room, (Box((2, 2, 2), (4, 3, 3), "wall"),), {"wall": Noise((1, 1, 1), 0.01)}, (1, 1, 2))


def test_rejects_unknown_scene_name():
    with pytest.raises(ValueError, match="unknown scene 'garage'"):
        get_scene("garage")
