"""The numpy/Pillow test transform: sizes, crop offsets and normalisation, exactly."""

import numpy as np
import pytest
from PIL import Image

from larpose.bundle import Preprocess
from larpose.preprocess import crop_box, normalize_chw, preprocess_image, resize_and_crop, resized_size

PARAMS = Preprocess(resize_shorter=8, crop_size=6, mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))


@pytest.mark.parametrize(
    ("size", "expected"),
    [((640, 480), (341, 256)), ((480, 640), (256, 341)), ((300, 300), (256, 256)), ((257, 256), (257, 256))],
)
def test_resized_size_floors_longer_side(size, expected):
    assert resized_size(*size, 256) == expected


def test_crop_box_floors_offsets():
    assert crop_box(341, 256, 224) == (58, 16, 282, 240)
    assert crop_box(9, 8, 6) == (1, 1, 7, 7)
    with pytest.raises(ValueError, match="does not fit"):
        crop_box(5, 8, 6)


def test_normalize_exact_values():
    rgb = np.array([[[0, 255, 51]]], dtype=np.uint8)
    out = normalize_chw(rgb, PARAMS)
    assert out.dtype == np.float32 and out.shape == (3, 1, 1)
    mean = np.float32(PARAMS.mean)
    std = np.float32(PARAMS.std)
    expected = (np.float32([0.0, 1.0, np.float32(51) / np.float32(255)]) - mean) / std
    np.testing.assert_array_equal(out[:, 0, 0], expected)


def test_identity_resize_is_a_plain_crop(rng):
    rgb = rng.integers(0, 256, size=(8, 11, 3), dtype=np.uint8)  # shorter side already 8
    out = preprocess_image(Image.fromarray(rgb), PARAMS)
    np.testing.assert_array_equal(out, normalize_chw(rgb[1:7, 2:8], PARAMS))


def test_resize_uses_pillow_bilinear(rng):
    rgb = rng.integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    image = Image.fromarray(rgb)
    cropped = np.asarray(resize_and_crop(image, PARAMS))
    expected = np.asarray(image.resize((12, 8), Image.Resampling.BILINEAR))[1:7, 3:9]
    np.testing.assert_array_equal(cropped, expected)
    assert preprocess_image(image, PARAMS).shape == (3, 6, 6)


def test_rejects_non_rgb():
    with pytest.raises(ValueError, match="mode 'L'"):
        preprocess_image(Image.new("L", (8, 8)), PARAMS)
