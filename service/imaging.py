"""Safe image decoding for uploads: bounded formats, size caps before decoding, 8-bit RGB out.

Decoding, in order: reject empty input; ``Image.open(..., formats=ALLOWED_FORMATS)`` reads only
the header; reject ``width * height > max_pixels`` (decompression bombs) and
``longer side / shorter side > max_aspect_ratio`` before any pixel is decoded (preprocessing
scales the shorter side up or down to a fixed length, so the aspect ratio bounds the resized
image: a 40000x1 PNG would otherwise become 5.76 million x 144 pixels); decode fully (a truncated file is an error, ``ImageFile.LOAD_TRUNCATED_IMAGES`` is left
at its default False); apply the EXIF orientation; convert to 8-bit RGB: 16-bit grayscale is
scaled to 8 bits (v * 255 / 65535, rounded; in blocks of rows, so the temporaries stay small
whatever the size), palette, grayscale and CMYK are converted, and an
alpha channel is dropped (colours are kept as stored, not composited). Animated files give their
first frame.
"""

from __future__ import annotations

import io

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from larpose.errors import LarposeError

ALLOWED_FORMATS = ("JPEG", "PNG", "WEBP")
ALLOWED_MEDIA_TYPES = ("image/jpeg", "image/png", "image/webp")
_SIXTEEN_BIT_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")
_ROWS_PER_BLOCK = 64


class ImageDecodeError(LarposeError):
    """An upload that is not a usable image. `code` is the stable problem code of the API."""

    def __init__(self, code: str, message: str):
        self.code = code
        super().__init__(message)


class ImageTooLarge(ImageDecodeError):
    """The image's dimensions exceed the pixel cap (possibly a decompression bomb)."""

    def __init__(self, width: int, height: int, max_pixels: int):
        self.width, self.height, self.max_pixels = width, height, max_pixels
        super().__init__(
            "image_too_large",
            f"image is {width}x{height} = {width * height} pixels, above the limit of {max_pixels}",
        )


class ImageAspectRatioTooLarge(ImageDecodeError):
    """The image is too elongated: its resized copy would be huge (see the module docstring)."""

    def __init__(self, width: int, height: int, max_aspect_ratio: float):
        super().__init__(
            "aspect_ratio_too_large",
            f"image is {width}x{height}, aspect ratio {max(width, height) / min(width, height):.1f}, "
            f"above the limit of {max_aspect_ratio:g}",
        )


def _sixteen_bit_to_l(image: Image.Image) -> Image.Image:
    """16-bit (or 32-bit integer) grayscale -> 'L': clip to [0, 65535], v * 255 / 65535 rounded.

    Block by block of rows, so nothing but the 1-byte-per-pixel result grows with the image.
    """
    width, height = image.size
    out = np.empty((height, width), dtype=np.uint8)
    for top in range(0, height, _ROWS_PER_BLOCK):
        bottom = min(top + _ROWS_PER_BLOCK, height)
        block = np.clip(np.asarray(image.crop((0, top, width, bottom))), 0, 65535).astype(np.uint32)
        out[top:bottom] = (block * 255 + 32767) // 65535
    return Image.fromarray(out)


def _to_rgb8(image: Image.Image) -> Image.Image:
    if image.mode == "RGB":
        return image
    if image.mode in _SIXTEEN_BIT_MODES:
        image = _sixteen_bit_to_l(image)
    return image.convert("RGB")


def _corrupt(exc: Exception, part: str) -> ImageDecodeError:
    """Pillow's decoding failure as 'truncated_image' (data ends early) or 'invalid_image'."""
    if isinstance(exc, EOFError) or "truncat" in str(exc).lower():
        return ImageDecodeError("truncated_image", f"{part} is truncated: {exc}")
    return ImageDecodeError("invalid_image", f"{part} is corrupt: {exc}")


def decode_image(data: bytes, max_pixels: int, max_aspect_ratio: float) -> Image.Image:
    """Decode JPEG/PNG/WEBP bytes into a loaded 8-bit RGB image, upright per EXIF.

    Raises ImageDecodeError with code 'empty_image', 'invalid_image' or 'truncated_image', and
    before decoding ImageTooLarge (code 'image_too_large') when width * height > max_pixels or
    ImageAspectRatioTooLarge (code 'aspect_ratio_too_large') when the longer side is more than
    `max_aspect_ratio` times the shorter.
    """
    if not data:
        raise ImageDecodeError("empty_image", "the image is empty (0 bytes)")
    try:
        image = Image.open(io.BytesIO(data), formats=ALLOWED_FORMATS)
    except UnidentifiedImageError:
        raise ImageDecodeError(
            "invalid_image", f"not a decodable image; accepted formats: {', '.join(ALLOWED_FORMATS)}"
        ) from None
    except Image.DecompressionBombError:
        raise ImageDecodeError("image_too_large", "image dimensions exceed Pillow's decompression-bomb limit") from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise _corrupt(exc, "image header") from None
    width, height = image.size
    if width <= 0 or height <= 0:
        raise ImageDecodeError("invalid_image", f"image has no pixels ({width}x{height})")
    if width * height > max_pixels:
        raise ImageTooLarge(width, height, max_pixels)
    if max(width, height) > max_aspect_ratio * min(width, height):
        raise ImageAspectRatioTooLarge(width, height, max_aspect_ratio)
    try:
        image.load()
        image = ImageOps.exif_transpose(image)
        return _to_rgb8(image)
    except Image.DecompressionBombError:
        raise ImageDecodeError("image_too_large", "image dimensions exceed Pillow's decompression-bomb limit") from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise _corrupt(exc, "image data") from None
