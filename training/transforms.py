"""Image preprocessing for training and evaluation, written in torch (no torchvision).

Mirrors the reference's 'baseline' transforms (MST ``util/utils.py``):

- train: resize the shorter side, random square crop, colour jitter (brightness 0.5, contrast 0.5,
  saturation 0.5, hue 0.2), to [0, 1], normalise with the backbone's ImageNet statistics;
- test: resize the shorter side, centre crop, to [0, 1], normalise.

The resize (Pillow bilinear, longer side floored) and the centre-crop box are those of the
service's ``larpose.preprocess`` (imported, so training and serving see the same pixels; the
centre offset is floored where torchvision rounds half to even, a 1 px difference for odd margins).
The crop only changes pixels: pose labels stay those of the full frame, as in the reference.
Randomness comes from an explicit ``torch.Generator``, so every sample's augmentation is
reproducible from a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from larpose.preprocess import crop_box, resized_size
from models.efficientnet_lite import IMAGENET_WEIGHTS_MEAN, IMAGENET_WEIGHTS_STD

_GRAY_WEIGHTS = (0.2989, 0.587, 0.114)  # ITU-R 601-2 luma, as torchvision's rgb_to_grayscale


@dataclass(frozen=True)
class ColorJitterConfig:
    """Factor ranges: brightness/contrast/saturation in [1 - v, 1 + v] (floored at 0), hue in [-h, h]."""

    brightness: float = 0.5
    contrast: float = 0.5
    saturation: float = 0.5
    hue: float = 0.2


@dataclass(frozen=True)
class ImageConfig:
    """Network input: shorter side resized to `resize` px, then a `crop` x `crop` px square, then
    (x - mean) / std per channel in [0, 1] units. The default mean/std are those the backbone's
    ImageNet weights expect (Lite0: 0.5 / 0.5; the reference's B0 used 0.485.../0.229...)."""

    resize: int = 256
    crop: int = 224
    mean: tuple[float, float, float] = IMAGENET_WEIGHTS_MEAN
    std: tuple[float, float, float] = IMAGENET_WEIGHTS_STD
    jitter: ColorJitterConfig = ColorJitterConfig()

    def __post_init__(self) -> None:
        if self.crop > self.resize:
            raise ValueError(f"crop {self.crop} px exceeds the resized shorter side {self.resize} px")
        object.__setattr__(self, "mean", tuple(self.mean))
        object.__setattr__(self, "std", tuple(self.std))


def load_rgb(path: str | Path) -> Image.Image:
    """An 8-bit RGB PIL image (the colour frame of a dataset)."""
    with Image.open(path) as img:
        return img.convert("RGB")


def resize_shorter(img: Image.Image, shorter: int) -> Image.Image:
    """Pillow bilinear resize of the shorter side to `shorter` px (no-op when already that size)."""
    size = resized_size(img.width, img.height, shorter)
    if size == img.size:
        return img
    return img.resize(size, Image.BILINEAR)


def to_tensor(img: Image.Image) -> torch.Tensor:
    """(3, H, W) float32 in [0, 1] from an RGB PIL image."""
    arr = np.asarray(img, dtype=np.uint8)
    return torch.from_numpy(arr.copy()).permute(2, 0, 1).float().div_(255.0)


def center_crop(img_3hw: torch.Tensor, size: int) -> torch.Tensor:
    """The `size` square at larpose.preprocess's centre offsets ((W - size) // 2, (H - size) // 2)."""
    left, top, right, bottom = crop_box(img_3hw.shape[-1], img_3hw.shape[-2], size)
    return img_3hw[..., top:bottom, left:right]


def random_crop(img_3hw: torch.Tensor, size: int, generator: torch.Generator) -> torch.Tensor:
    """A `size` square at a uniform offset in [0, H - size] x [0, W - size]."""
    height, width = img_3hw.shape[-2:]
    if size > height or size > width:
        raise ValueError(f"crop {size} px larger than the image {width}x{height}")
    top = int(torch.randint(0, height - size + 1, (1,), generator=generator))
    left = int(torch.randint(0, width - size + 1, (1,), generator=generator))
    return img_3hw[..., top:top + size, left:left + size]


def normalize(img_3hw: torch.Tensor, mean: tuple[float, ...], std: tuple[float, ...]) -> torch.Tensor:
    mean_t = torch.tensor(mean, dtype=img_3hw.dtype).view(3, 1, 1)
    std_t = torch.tensor(std, dtype=img_3hw.dtype).view(3, 1, 1)
    return (img_3hw - mean_t) / std_t


def grayscale(img_3hw: torch.Tensor) -> torch.Tensor:
    """(1, H, W) luma of a [0, 1] RGB image."""
    r, g, b = img_3hw.unbind(-3)
    return (_GRAY_WEIGHTS[0] * r + _GRAY_WEIGHTS[1] * g + _GRAY_WEIGHTS[2] * b).unsqueeze(-3)


def _blend(img: torch.Tensor, other: torch.Tensor, factor: float) -> torch.Tensor:
    return (factor * img + (1.0 - factor) * other).clamp(0.0, 1.0)


def adjust_brightness(img_3hw: torch.Tensor, factor: float) -> torch.Tensor:
    return _blend(img_3hw, torch.zeros_like(img_3hw), factor)


def adjust_contrast(img_3hw: torch.Tensor, factor: float) -> torch.Tensor:
    return _blend(img_3hw, grayscale(img_3hw).mean(), factor)


def adjust_saturation(img_3hw: torch.Tensor, factor: float) -> torch.Tensor:
    return _blend(img_3hw, grayscale(img_3hw), factor)


def rgb_to_hsv(img_3hw: torch.Tensor) -> torch.Tensor:
    """HSV (3, H, W), all channels in [0, 1], of a [0, 1] RGB image (hue as a fraction of a turn)."""
    r, g, b = img_3hw.unbind(-3)
    maxc, _ = img_3hw.max(dim=-3)
    minc, _ = img_3hw.min(dim=-3)
    chroma = maxc - minc
    safe_chroma = torch.where(chroma > 0, chroma, torch.ones_like(chroma))
    sat = chroma / torch.where(maxc > 0, maxc, torch.ones_like(maxc))
    hue_r = ((g - b) / safe_chroma) % 6.0
    hue_g = (b - r) / safe_chroma + 2.0
    hue_b = (r - g) / safe_chroma + 4.0
    hue = torch.where(maxc == r, hue_r, torch.where(maxc == g, hue_g, hue_b))
    hue = torch.where(chroma > 0, hue / 6.0, torch.zeros_like(hue)) % 1.0
    return torch.stack([hue, sat, maxc], dim=-3)


def hsv_to_rgb(img_3hw: torch.Tensor) -> torch.Tensor:
    """Inverse of rgb_to_hsv."""
    hue, sat, val = img_3hw.unbind(-3)
    sector = hue * 6.0
    k = torch.stack([(5.0 + sector) % 6.0, (3.0 + sector) % 6.0, (1.0 + sector) % 6.0], dim=-3)
    ramp = torch.clamp(torch.minimum(k, 4.0 - k), 0.0, 1.0)
    return val.unsqueeze(-3) - (val * sat).unsqueeze(-3) * ramp


def adjust_hue(img_3hw: torch.Tensor, shift: float) -> torch.Tensor:
    """Rotate the hue by `shift` turns (|shift| <= 0.5)."""
    hsv = rgb_to_hsv(img_3hw)
    hsv = torch.stack([(hsv[..., 0, :, :] + shift) % 1.0, hsv[..., 1, :, :], hsv[..., 2, :, :]], dim=-3)
    return hsv_to_rgb(hsv).clamp(0.0, 1.0)


def color_jitter(img_3hw: torch.Tensor, config: ColorJitterConfig, generator: torch.Generator) -> torch.Tensor:
    """torchvision ColorJitter semantics: the four adjustments in a random order, each with a factor
    drawn uniformly from its range. Input and output (3, H, W) in [0, 1]."""
    def uniform(low: float, high: float) -> float:
        return float(low + (high - low) * torch.rand((), generator=generator))

    order = torch.randperm(4, generator=generator).tolist()
    factors = (
        uniform(max(0.0, 1 - config.brightness), 1 + config.brightness),
        uniform(max(0.0, 1 - config.contrast), 1 + config.contrast),
        uniform(max(0.0, 1 - config.saturation), 1 + config.saturation),
        uniform(-config.hue, config.hue),
    )
    ops = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
    out = img_3hw
    for i in order:
        out = ops[i](out, factors[i])
    return out


def test_transform(img: Image.Image, config: ImageConfig) -> torch.Tensor:
    """Deterministic network input (3, crop, crop): resize, centre crop, normalise."""
    x = to_tensor(resize_shorter(img, config.resize))
    return normalize(center_crop(x, config.crop), config.mean, config.std)


def train_transform(img: Image.Image, config: ImageConfig, generator: torch.Generator) -> torch.Tensor:
    """Augmented network input (3, crop, crop): resize, random crop, colour jitter, normalise."""
    x = to_tensor(resize_shorter(img, config.resize))
    x = color_jitter(random_crop(x, config.crop, generator), config.jitter, generator)
    return normalize(x, config.mean, config.std)


# pytest would otherwise collect `test_transform` from modules that import it by name.
test_transform.__test__ = False
