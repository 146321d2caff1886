"""The test transform, numpy/Pillow (torch-free); parameters come from the bundle's Preprocess.

Exactly, for an 8-bit RGB image of width W and height H (``training/transforms.py`` mirrors it):

1. Resize with ``PIL.Image.Image.resize(..., Image.Resampling.BILINEAR)`` on the uint8 RGB image
   so the shorter side becomes ``resize_shorter``; the longer side becomes
   ``(longer * resize_shorter) // shorter`` (integer floor, as torchvision's Resize(int)).
   When W == H both sides become ``resize_shorter``. An image already at that size is not resampled.
2. Centre crop of side ``crop_size`` from the resized image (w, h):
   ``left = (w - crop_size) // 2``, ``top = (h - crop_size) // 2`` (integer floor), box
   ``(left, top, left + crop_size, top + crop_size)``.
3. To float32 CHW: ``x = (u8.astype(float32) / 255 - mean) / std``, each step in float32,
   mean and std per RGB channel as float32, then transpose HWC -> CHW.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from larpose.bundle import Preprocess


def resized_size(width: int, height: int, resize_shorter: int) -> tuple[int, int]:
    """(width, height) after resizing the shorter side to `resize_shorter`, longer side floored."""
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if width <= height:
        return resize_shorter, (height * resize_shorter) // width
    return (width * resize_shorter) // height, resize_shorter


def crop_box(width: int, height: int, crop_size: int) -> tuple[int, int, int, int]:
    """Centre-crop box (left, top, right, bottom), offsets floored: left = (width - crop) // 2."""
    if crop_size > width or crop_size > height:
        raise ValueError(f"crop {crop_size} does not fit an image of {width}x{height}")
    left = (width - crop_size) // 2
    top = (height - crop_size) // 2
    return left, top, left + crop_size, top + crop_size


def resize_and_crop(image: Image.Image, params: Preprocess) -> Image.Image:
    """Steps 1-2 of the transform: RGB uint8 image -> crop_size x crop_size RGB image."""
    if image.mode != "RGB":
        raise ValueError(f"expected an 8-bit RGB image, got mode {image.mode!r}")
    size = resized_size(image.width, image.height, params.resize_shorter)
    if size != image.size:
        image = image.resize(size, Image.Resampling.BILINEAR)
    return image.crop(crop_box(image.width, image.height, params.crop_size))


def normalize_chw(rgb_hw3: np.ndarray, params: Preprocess) -> np.ndarray:
    """Step 3: uint8 (H, W, 3) -> float32 (3, H, W), (x / 255 - mean) / std in float32."""
    if rgb_hw3.dtype != np.uint8 or rgb_hw3.ndim != 3 or rgb_hw3.shape[2] != 3:
        raise ValueError(f"expected uint8 (H, W, 3), got {rgb_hw3.dtype} {rgb_hw3.shape}")
    mean = np.asarray(params.mean, dtype=np.float32)
    std = np.asarray(params.std, dtype=np.float32)
    x_hw3 = (rgb_hw3.astype(np.float32) / np.float32(255.0) - mean) / std
    return np.ascontiguousarray(x_hw3.transpose(2, 0, 1))


def preprocess_image(image: Image.Image, params: Preprocess) -> np.ndarray:
    """The whole test transform: RGB PIL image -> float32 (3, crop_size, crop_size)."""
    return normalize_chw(np.asarray(resize_and_crop(image, params)), params)
