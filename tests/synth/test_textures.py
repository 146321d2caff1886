import numpy as np
import pytest

from larpose.synth.scenes import SCENES, get_scene
from larpose.synth.textures import (
    Checker,
    Noise,
    Photo,
    Products,
    TextureAtlas,
    load_photo,
    mip_pyramid,
    texture_image,
)


def test_mip_pyramid_halves_with_box_filter_and_repeats_odd_edges():
    image = np.arange(16, dtype=np.uint8).reshape(4, 4, 1).repeat(3, axis=2) * 10
    levels = mip_pyramid(image)
    assert [lv.shape[:2] for lv in levels] == [(4, 4), (2, 2), (1, 1)]
    np.testing.assert_array_equal(levels[1][:, :, 0], [[25, 45], [105, 125]])
    np.testing.assert_array_equal(levels[2][:, :, 0], [[75]])
    odd = mip_pyramid(np.zeros((3, 5, 3), np.uint8))
    assert [lv.shape[:2] for lv in odd] == [(3, 5), (2, 3), (1, 2), (1, 1)]


def test_atlas_samples_nearest_texel_wraps_and_picks_level_by_footprint():
    a, b = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)
    noise = Noise((0.5, 0.5, 0.5), 0.02, size_px=(8, 8))
    atlas = TextureAtlas.build([noise, Checker(a, b, cell_px=1, texel_m=0.01, cells=(2, 2))])
    tex = np.ones(5, np.int64)
    u = np.array([0.005, 0.015, 0.025, 0.005, 0.005], np.float32)  # the third wraps to column 0
    v = np.array([0.005, 0.005, 0.005, 0.015, 0.005], np.float32)
    fine = np.full(5, 0.001, np.float32)
    np.testing.assert_array_equal(atlas.sample(tex, u, v, fine)[:4], [[255, 0, 0], [0, 0, 255], [255, 0, 0], [0, 0, 255]])
    coarse = np.full(5, 0.02, np.float32)  # two texels per pixel: level 1, the 2x2 average
    np.testing.assert_array_equal(atlas.sample(tex, u, v, coarse), np.tile([128, 0, 128], (5, 1)))
    huge = np.full(5, 100.0, np.float32)  # beyond the coarsest level: clamped to it
    np.testing.assert_array_equal(atlas.sample(tex, u, v, huge), np.tile([128, 0, 128], (5, 1)))
    assert atlas.levels.tolist() == [4, 2]


def test_photo_is_cropped_resized_and_tinted():
    image = texture_image(Photo("brick", (64, 32), 0.01, tint=(1.0, 0.5, 0.25)))
    assert image.shape == (32, 64, 3) and image.dtype == np.uint8
    means = image.reshape(-1, 3).astype(float).mean(axis=0)
    np.testing.assert_allclose(means[1:] / means[0], [0.5, 0.25], atol=0.01)
    assert load_photo("astronaut").shape == (512, 512, 3)


def test_procedural_textures_depend_on_their_seed_only():
    np.random.seed(1)
    first = texture_image(Products(seed=5, texel_m=0.005))
    np.random.seed(2)
    again = texture_image(Products(seed=5, texel_m=0.005))
    other = texture_image(Products(seed=6, texel_m=0.005))
    np.testing.assert_array_equal(first, again)
    assert np.abs(first.astype(int) - other.astype(int)).mean() > 10


@pytest.mark.parametrize("name", list(SCENES))
def test_scene_textures_are_informative(name):
    scene = get_scene(name)
    photos = [n for n, spec in scene.textures.items() if isinstance(spec, Photo)]
    assert len(photos) >= 2
    stds = {n: float(texture_image(spec).std()) for n, spec in scene.textures.items()}
    assert min(stds.values()) > 0.5, stds  # no flat texture
    assert np.median(list(stds.values())) > 5
