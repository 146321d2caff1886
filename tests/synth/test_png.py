import io

import numpy as np
import pytest
from PIL import Image

from larpose.synth.png import encode_png_rgb


@pytest.mark.parametrize("shape", [(48, 64, 3), (1, 1, 3), (7, 3, 3)])
def test_png_round_trips_through_pillow(rng, shape):
    rgb = rng.integers(0, 256, size=shape, dtype=np.uint8)
    data = encode_png_rgb(rgb)
    with Image.open(io.BytesIO(data)) as image:
        assert (image.format, image.mode, image.size) == ("PNG", "RGB", (shape[1], shape[0]))
        np.testing.assert_array_equal(np.asarray(image), rgb)


def test_png_is_deterministic_and_compresses_smooth_images():
    ramp = np.broadcast_to(np.arange(256, dtype=np.uint8)[None, :, None], (64, 256, 3)).copy()
    assert encode_png_rgb(ramp) == encode_png_rgb(ramp.copy())
    assert len(encode_png_rgb(ramp)) < ramp.nbytes / 20


def test_rejects_non_rgb_uint8():
    with pytest.raises(ValueError, match="uint8"):
        encode_png_rgb(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        encode_png_rgb(np.zeros((4, 4), np.uint8))
