import colorsys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from PIL import Image  # noqa: E402

from larpose.bundle import Preprocess  # noqa: E402
from larpose.preprocess import preprocess_image  # noqa: E402
from training.transforms import (  # noqa: E402
    ColorJitterConfig,
    ImageConfig,
    adjust_hue,
    color_jitter,
    hsv_to_rgb,
    random_crop,
    resize_shorter,
    rgb_to_hsv,
    test_transform,
    to_tensor,
    train_transform,
)

NO_JITTER = ColorJitterConfig(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)


def _image(rng, width, height) -> Image.Image:
    return Image.fromarray(rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8))


def test_test_transform_matches_hand_computation(rng):
    img = _image(rng, 10, 8)  # shorter side already 8: no resampling
    config = ImageConfig(resize=8, crop=6, mean=(0.1, 0.2, 0.3), std=(0.5, 0.25, 2.0))
    out = test_transform(img, config)
    arr = np.asarray(img, dtype=np.float32)[1:7, 2:8] / 255.0  # top (8-6)//2 = 1, left (10-6)//2 = 2
    expected = (arr - np.array([0.1, 0.2, 0.3], np.float32)) / np.array([0.5, 0.25, 2.0], np.float32)
    assert out.dtype == torch.float32 and out.shape == (3, 6, 6)
    np.testing.assert_allclose(out.numpy(), expected.transpose(2, 0, 1), rtol=0, atol=1e-6)
    assert torch.equal(out, test_transform(img, config))


def test_test_transform_is_the_service_preprocess(rng):
    img = _image(rng, 64, 48)
    config = ImageConfig(resize=40, crop=31)
    params = Preprocess(resize_shorter=40, crop_size=31, mean=config.mean, std=config.std)
    np.testing.assert_allclose(test_transform(img, config).numpy(), preprocess_image(img, params), rtol=0, atol=1e-6)


def test_convention_resize_floors_the_longer_side():
    img = Image.new("RGB", (640, 480))
    assert resize_shorter(img, 256).size == (341, 256)
    assert resize_shorter(Image.new("RGB", (240, 320)), 144).size == (144, 192)


def test_random_crop_is_an_exact_window_reproducible_from_the_seed(rng):
    x = to_tensor(_image(rng, 20, 16))
    offsets = set()
    for seed in range(40):
        crop = random_crop(x, 12, torch.Generator().manual_seed(seed))
        assert torch.equal(crop, random_crop(x, 12, torch.Generator().manual_seed(seed)))
        found = [(t, l) for t in range(5) for l in range(9) if torch.equal(x[:, t:t + 12, l:l + 12], crop)]
        assert len(found) == 1
        offsets.add(found[0])
    assert len(offsets) > 10  # offsets vary over [0, 4] x [0, 8]


def test_train_transform_without_jitter_is_a_normalised_window(rng):
    img = _image(rng, 24, 18)  # shorter side already 18: no resampling
    config = ImageConfig(resize=18, crop=12, jitter=NO_JITTER)
    out = train_transform(img, config, torch.Generator().manual_seed(3))
    assert out.shape == (3, 12, 12)
    x = (to_tensor(img) - torch.tensor(config.mean).view(3, 1, 1)) / torch.tensor(config.std).view(3, 1, 1)
    matches = [(t, l) for t in range(7) for l in range(13) if torch.allclose(x[:, t:t + 12, l:l + 12], out, atol=1e-6)]
    assert len(matches) == 1


def test_brightness_jitter_scales_every_pixel_by_one_factor_in_range(rng):
    x = torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(0)) * 0.6 + 0.01  # no clipping below 1.5 x
    config = ColorJitterConfig(brightness=0.5, contrast=0.0, saturation=0.0, hue=0.0)
    factors = []
    for seed in range(30):
        ratio = color_jitter(x, config, torch.Generator().manual_seed(seed)) / x
        assert float(ratio.max() - ratio.min()) < 1e-5
        factors.append(float(ratio.mean()))
    assert 0.5 <= min(factors) < 0.8 and 1.2 < max(factors) <= 1.5


def test_jitter_stays_in_range_changes_images_and_is_seeded(rng):
    x = to_tensor(_image(rng, 16, 16))
    config = ColorJitterConfig()
    outs = [color_jitter(x, config, torch.Generator().manual_seed(s)) for s in range(5)]
    for out in outs:
        assert out.shape == x.shape and float(out.min()) >= 0.0 and float(out.max()) <= 1.0
        assert float((out - x).abs().mean()) > 1e-3
    assert torch.equal(outs[0], color_jitter(x, config, torch.Generator().manual_seed(0)))
    assert not torch.equal(outs[0], outs[1])


def test_saturation_and_hue_leave_gray_pixels_unchanged():
    gray = torch.full((3, 4, 4), 0.37)
    config = ColorJitterConfig(brightness=0.0, contrast=0.5, saturation=0.5, hue=0.2)
    out = color_jitter(gray, config, torch.Generator().manual_seed(1))
    torch.testing.assert_close(out, gray, atol=1e-4, rtol=0)  # luma weights sum to 0.9999


def test_hsv_matches_colorsys_and_round_trips(rng):
    rgb = rng.random((50, 3))
    rgb[0] = [0.2, 0.2, 0.2]  # gray: hue 0
    rgb[1] = [1.0, 0.0, 0.0]
    x = torch.from_numpy(rgb.T.reshape(3, 5, 10)).float()
    hsv = rgb_to_hsv(x).reshape(3, -1).T.numpy()
    expected = np.array([colorsys.rgb_to_hsv(*c) for c in rgb])
    np.testing.assert_allclose(hsv, expected, atol=1e-5)
    torch.testing.assert_close(hsv_to_rgb(rgb_to_hsv(x)), x, atol=1e-5, rtol=0)
    shifted = adjust_hue(x, 0.25).reshape(3, -1).T.numpy()
    expected_shift = np.array([colorsys.hsv_to_rgb((h + 0.25) % 1.0, s, v) for h, s, v in expected])
    np.testing.assert_allclose(shifted, expected_shift, atol=1e-5)


def test_rejects_crop_larger_than_resize():
    with pytest.raises(ValueError, match="crop"):
        ImageConfig(resize=64, crop=72)


def test_convention_crops_keep_the_frame_label(tiny_dataset):
    """Augmentation changes pixels only: a batch is images, the label is the full frame's pose."""
    from training.datasets import FrameImages, load_dataset

    _, train, _ = load_dataset(tiny_dataset)
    np.testing.assert_array_equal(train.poses, np.concatenate([train.labels.t, train.labels.q], -1).astype(np.float32))
    rows = np.array([0, 5])
    for crop in (40, 56):
        images = FrameImages(tiny_dataset, train.labels, ImageConfig(resize=64, crop=crop), seed=1)
        batch = images.train_batch(rows, epoch=0)
        assert isinstance(batch, torch.Tensor) and batch.shape == (2, 3, crop, crop)
        assert torch.equal(batch, images.train_batch(rows, epoch=0))  # seeded by (seed, epoch, row)
        assert not torch.equal(batch, images.train_batch(rows, epoch=1))
