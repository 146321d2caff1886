"""Safe decoding: formats, pixel cap before decoding, EXIF orientation, 8-bit RGB conversion."""

import io
import tracemalloc

import numpy as np
import pytest
from PIL import Image

from service.imaging import ImageDecodeError, ImageTooLarge, decode_image
from tests.service.conftest import encode_image

MAX = 1_000_000
ASPECT = 10.0


def _exif_rotated_jpeg(array_hw3: np.ndarray, orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    buffer = io.BytesIO()
    Image.fromarray(array_hw3).save(buffer, format="JPEG", exif=exif, quality=95)
    return buffer.getvalue()


@pytest.mark.parametrize("fmt", ["PNG", "WEBP"])
def test_lossless_round_trip(rng, fmt):
    rgb = rng.integers(0, 256, size=(12, 20, 3), dtype=np.uint8)
    args = {"lossless": True} if fmt == "WEBP" else {}
    image = decode_image(encode_image(rgb, fmt, **args), MAX, ASPECT)
    assert image.mode == "RGB" and image.size == (20, 12)
    np.testing.assert_array_equal(np.asarray(image), rgb)


def test_jpeg_decodes_to_rgb(rng):
    rgb = np.full((16, 24, 3), 120, dtype=np.uint8)
    image = decode_image(encode_image(rgb, "JPEG", quality=95), MAX, ASPECT)
    assert image.mode == "RGB" and image.size == (24, 16)
    assert np.abs(np.asarray(image).astype(int) - 120).max() <= 2


def test_exif_orientation_is_applied():
    rgb = np.zeros((10, 30, 3), dtype=np.uint8)
    rgb[:, :5] = 255  # a white band on the left
    image = decode_image(_exif_rotated_jpeg(rgb, orientation=6), MAX, ASPECT)  # 6: rotate 90 degrees clockwise to view
    assert image.size == (10, 30)
    pixels = np.asarray(image).astype(int)
    assert pixels[:5].mean() > 200 and pixels[-5:].mean() < 50  # the band is now on top


@pytest.mark.parametrize(
    ("image", "expected"),
    [
        (Image.fromarray(np.array([[0, 128, 255]], dtype=np.uint8)), [[0, 0, 0], [128] * 3, [255] * 3]),
        (Image.fromarray(np.array([[0, 65535, 2570]], dtype=np.uint16)), [[0, 0, 0], [255] * 3, [10] * 3]),
        (Image.fromarray(np.array([[[10, 20, 30, 0], [40, 50, 60, 255]]], dtype=np.uint8)), [[10, 20, 30], [40, 50, 60]]),
    ],
    ids=["grayscale", "16-bit grayscale", "rgba drops alpha"],
)
def test_converts_to_8bit_rgb(image, expected):
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    out = decode_image(buffer.getvalue(), MAX, ASPECT)
    assert out.mode == "RGB"
    np.testing.assert_array_equal(np.asarray(out)[0], np.array(expected, dtype=np.uint8))


def test_palette_converts_to_rgb():
    image = Image.new("P", (2, 1))
    image.putpalette([255, 0, 0, 0, 0, 255] + [0] * 762)
    image.putpixel((1, 0), 1)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    out = decode_image(buffer.getvalue(), MAX, ASPECT)
    np.testing.assert_array_equal(np.asarray(out)[0], [[255, 0, 0], [0, 0, 255]])


def test_rejects_empty():
    with pytest.raises(ImageDecodeError) as info:
        decode_image(b"", MAX, ASPECT)
    assert info.value.code == "empty_image"


@pytest.mark.parametrize("data", [b"hello, not an image", encode_image(np.zeros((4, 4, 3), np.uint8), "GIF"),
                                  encode_image(np.zeros((4, 4, 3), np.uint8), "BMP")],
                         ids=["text", "gif", "bmp"])
def test_rejects_other_formats(data):
    with pytest.raises(ImageDecodeError, match="accepted formats: JPEG, PNG, WEBP") as info:
        decode_image(data, MAX, ASPECT)
    assert info.value.code == "invalid_image"


@pytest.mark.parametrize("fmt", ["PNG", "JPEG"])
def test_rejects_truncated(rng, fmt):
    data = encode_image(rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8), fmt)
    with pytest.raises(ImageDecodeError) as info:
        decode_image(data[: len(data) // 2], MAX, ASPECT)
    assert info.value.code == "truncated_image"


def test_rejects_too_many_pixels_before_decoding():
    # A 2000 x 1000 bilevel PNG: a few hundred bytes on the wire, 2 MP decoded.
    buffer = io.BytesIO()
    Image.new("1", (2000, 1000)).save(buffer, format="PNG")
    assert len(buffer.getvalue()) < 2000
    with pytest.raises(ImageTooLarge, match="2000x1000 = 2000000 pixels, above the limit of 1000000") as info:
        decode_image(buffer.getvalue(), MAX, ASPECT)
    assert info.value.code == "image_too_large"
    assert decode_image(buffer.getvalue(), 2_000_000, ASPECT).size == (2000, 1000)


@pytest.mark.parametrize(("size", "accepted"), [((10, 1), True), ((1, 10), True), ((11, 1), False), ((1, 11), False),
                                                ((40000, 1), False)])
def test_aspect_ratio_cap_before_decoding(size, accepted):
    # 40000x1 passes the pixel cap, but resizing its short side to 144 px would make 5.76 million x 144 pixels.
    buffer = io.BytesIO()
    Image.new("RGB", size).save(buffer, format="PNG")
    if accepted:
        assert decode_image(buffer.getvalue(), MAX, ASPECT).size == size
        return
    with pytest.raises(ImageDecodeError, match=f"image is {size[0]}x{size[1]}, aspect ratio") as info:
        decode_image(buffer.getvalue(), MAX, ASPECT)
    assert info.value.code == "aspect_ratio_too_large"


def test_sixteen_bit_scaling_of_every_value():
    values = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    buffer = io.BytesIO()
    Image.fromarray(values).save(buffer, format="PNG")
    out = np.asarray(decode_image(buffer.getvalue(), MAX, ASPECT))
    expected = ((values.astype(np.int64) * 255 + 32767) // 65535).astype(np.uint8)
    np.testing.assert_array_equal(out, np.repeat(expected[..., None], 3, axis=2))


def test_sixteen_bit_conversion_memory_is_a_few_bytes_per_pixel():
    # numpy's buffers are traced; the int64 conversion this replaced peaked at over 16 bytes per pixel.
    side = 2000
    buffer = io.BytesIO()
    Image.fromarray(np.full((side, side), 40000, dtype=np.uint16)).save(buffer, format="PNG")
    tracemalloc.start()
    try:
        decode_image(buffer.getvalue(), 10 * side * side, ASPECT)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 2 * side * side, f"{peak / side / side:.1f} bytes per pixel"
