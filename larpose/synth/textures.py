"""Surface textures: scikit-image's bundled photographs and seeded procedural patterns.

A texture is a small frozen spec (data, part of a scene definition) that ``texture_image`` turns
into an (H, W, 3) uint8 image. Every spec carries ``texel_m``, the size of one texel on the
surface in metres, so a texture has a physical scale; faces repeat it (wrap around).
``TextureAtlas`` packs the mipmap pyramids of a scene's textures into one texel array and samples
it per pixel, picking the pyramid level from the pixel's footprint on the surface.

Photographs come from ``skimage.data`` (the ones shipped inside the wheel, no download);
grey ones are tinted. Procedural patterns draw their randomness from their own ``seed``, so a
scene's look depends on its definition only, never on the trajectory seed.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image

from larpose.errors import MissingExtraError

RGB = tuple[float, float, float]
"""A colour as floats in [0, 1]."""

MAX_LEVELS = 10
"""Most mipmap levels per texture (level 0 plus 9 halvings)."""


@dataclass(frozen=True)
class Photo:
    """A scikit-image photograph, centre-cropped to the aspect of `size_px` and resized to it.

    image: name of a ``skimage.data`` loader (e.g. "astronaut", "brick"). size_px: (width, height).
    tint: multiplies the colours (grey photos become coloured); contrast scales around the mean.
    """

    image: str
    size_px: tuple[int, int]
    texel_m: float
    tint: RGB = (1.0, 1.0, 1.0)
    contrast: float = 1.0


@dataclass(frozen=True)
class Checker:
    """Two-colour checkerboard of square cells, `cells` = (columns, rows) in one tile."""

    color_a: RGB
    color_b: RGB
    cell_px: int
    texel_m: float
    cells: tuple[int, int] = (2, 2)


@dataclass(frozen=True)
class Stripes:
    """Bands of `colors` with `widths_px`, vertical bands (varying along u) or horizontal ones."""

    colors: tuple[RGB, ...]
    widths_px: tuple[int, ...]
    texel_m: float
    vertical: bool = True
    length_px: int = 64
    grain: float = 0.04
    seed: int = 0


@dataclass(frozen=True)
class Noise:
    """A colour modulated by fractal value noise (plaster, concrete, painted walls)."""

    color: RGB
    texel_m: float
    contrast: float = 0.15
    feature_px: int = 32
    size_px: tuple[int, int] = (256, 256)
    seed: int = 0


@dataclass(frozen=True)
class Tiles:
    """Square tiles separated by grout lines, each tile's colour jittered by `variation`."""

    color: RGB
    grout: RGB
    tile_px: int
    grout_px: int
    texel_m: float
    tiles: tuple[int, int] = (4, 4)
    variation: float = 0.06
    seed: int = 0


@dataclass(frozen=True)
class Wood:
    """Planks along u of `plank_px` height with per-plank tone and stretched grain."""

    color: RGB
    texel_m: float
    plank_px: int = 32
    size_px: tuple[int, int] = (256, 256)
    seed: int = 0


@dataclass(frozen=True)
class Products:
    """One shelf row of product facings, repeated along the shelf.

    Each facing is a package with a vivid label, a band and a crop of one of `photos`; under the
    products runs the shelf edge with a price tag per facing. The tile is `width_px` wide and
    `height_px` high; facings are `facing_px` = (min, max) texels wide.
    """

    seed: int
    texel_m: float
    width_px: int = 240
    height_px: int = 80
    facing_px: tuple[int, int] = (16, 36)
    edge_px: int = 10
    photos: tuple[str, ...] = ("astronaut", "coffee", "chelsea", "rocket", "colorwheel", "immunohistochemistry")
    palette: tuple[RGB, ...] = ()


@dataclass(frozen=True)
class Cartons:
    """One cardboard carton face (tape, label, printed marks), repeated over a stack of cartons."""

    seed: int
    texel_m: float
    size_px: tuple[int, int] = (100, 80)
    color: RGB = (0.62, 0.46, 0.30)


TextureSpec = Photo | Checker | Stripes | Noise | Tiles | Wood | Products | Cartons


def texture_image(spec: TextureSpec) -> np.ndarray:
    """The (H, W, 3) uint8 image of a texture spec (deterministic)."""
    image = _MAKERS[type(spec)](spec)
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# Photographs


@lru_cache(maxsize=32)
def load_photo(name: str) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1] of a photograph bundled with scikit-image (grey -> 3 channels)."""
    try:
        import skimage.data
    except ImportError:
        raise MissingExtraError("synth", "scikit-image") from None
    loader = getattr(skimage.data, name, None)
    if loader is None:
        raise ValueError(f"skimage.data has no image {name!r}")
    image = np.asarray(loader())
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    elif image.dtype != np.uint8:
        image = np.clip(image * 255.0 if image.max() <= 1.0 else image, 0, 255).astype(np.uint8)
    image = image.astype(np.float32) / 255.0
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    elif image.shape[2] == 4:  # composite RGBA on white
        alpha = image[:, :, 3:]
        image = image[:, :, :3] * alpha + (1.0 - alpha)
    image.setflags(write=False)
    return image


def _fit(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Centre crop of float image (H, W, 3) to the aspect width:height, resized to (height, width)."""
    h, w = image.shape[:2]
    if w * height > h * width:
        crop_w = max(1, round(h * width / height))
        x0 = (w - crop_w) // 2
        image = image[:, x0 : x0 + crop_w]
    else:
        crop_h = max(1, round(w * height / width))
        y0 = (h - crop_h) // 2
        image = image[y0 : y0 + crop_h]
    channels = [
        np.asarray(Image.fromarray(np.ascontiguousarray(image[:, :, c])).resize((width, height), Image.Resampling.LANCZOS))
        for c in range(3)
    ]
    return np.clip(np.stack(channels, axis=2), 0.0, 1.0)


def _make_photo(spec: Photo) -> np.ndarray:
    image = _fit(load_photo(spec.image), *spec.size_px)
    mean = image.mean(axis=(0, 1), keepdims=True)
    image = mean + (image - mean) * spec.contrast
    return image * np.asarray(spec.tint, dtype=np.float32)


# ---------------------------------------------------------------------------------------------
# Procedural patterns


def value_noise(rng: np.random.Generator, height: int, width: int, feature_px: float, octaves: int = 4) -> np.ndarray:
    """(height, width) float32 fractal value noise, zero mean, unit standard deviation."""
    total = np.zeros((height, width), dtype=np.float32)
    amplitude, feature = 1.0, float(feature_px)
    for _ in range(octaves):
        gh, gw = max(2, int(np.ceil(height / feature)) + 1), max(2, int(np.ceil(width / feature)) + 1)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        layer = np.asarray(Image.fromarray(grid).resize((width, height), Image.Resampling.BICUBIC))
        total += amplitude * layer
        amplitude *= 0.5
        feature = max(1.0, feature / 2)
    std = float(total.std())
    return (total - total.mean()) / (std if std > 0 else 1.0)


def _solid(color: RGB, height: int, width: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(color, dtype=np.float32), (height, width, 3)).copy()


def _make_checker(spec: Checker) -> np.ndarray:
    nx, ny = spec.cells
    cols = np.arange(nx * spec.cell_px) // spec.cell_px
    rows = np.arange(ny * spec.cell_px) // spec.cell_px
    parity = (rows[:, None] + cols[None, :]) % 2 == 1
    return np.where(parity[:, :, None], np.asarray(spec.color_b, np.float32), np.asarray(spec.color_a, np.float32))


def _make_stripes(spec: Stripes) -> np.ndarray:
    if len(spec.colors) != len(spec.widths_px) or not spec.colors:
        raise ValueError("Stripes needs one width per colour")
    band = np.concatenate([np.full(w, i) for i, w in enumerate(spec.widths_px)])
    colors = np.asarray(spec.colors, dtype=np.float32)[band]  # (period, 3)
    image = np.broadcast_to(colors[None, :, :], (spec.length_px, len(band), 3))
    if not spec.vertical:
        image = np.swapaxes(image, 0, 1)
    image = image.copy()
    if spec.grain:
        rng = np.random.default_rng(spec.seed)
        image *= 1.0 + spec.grain * value_noise(rng, *image.shape[:2], feature_px=8)[:, :, None]
    return image


def _make_noise(spec: Noise) -> np.ndarray:
    rng = np.random.default_rng(spec.seed)
    width, height = spec.size_px
    field = value_noise(rng, height, width, spec.feature_px)
    tone = value_noise(rng, height, width, spec.feature_px * 4, octaves=1)
    image = _solid(spec.color, height, width) * (1.0 + spec.contrast * field)[:, :, None]
    return image * (1.0 + 0.3 * spec.contrast * tone)[:, :, None]


def _make_tiles(spec: Tiles) -> np.ndarray:
    rng = np.random.default_rng(spec.seed)
    nx, ny = spec.tiles
    height, width = ny * spec.tile_px, nx * spec.tile_px
    jitter = 1.0 + spec.variation * rng.standard_normal((ny, nx, 1)).astype(np.float32)
    tile_of_row = np.arange(height) // spec.tile_px
    tile_of_col = np.arange(width) // spec.tile_px
    image = np.asarray(spec.color, np.float32) * jitter[tile_of_row[:, None], tile_of_col[None, :]]
    image = image * (1.0 + 0.04 * value_noise(rng, height, width, 6)[:, :, None])
    grout_rows = (np.arange(height) % spec.tile_px) < spec.grout_px
    grout_cols = (np.arange(width) % spec.tile_px) < spec.grout_px
    grout = grout_rows[:, None] | grout_cols[None, :]
    image[grout] = np.asarray(spec.grout, np.float32)
    return image


def _make_wood(spec: Wood) -> np.ndarray:
    rng = np.random.default_rng(spec.seed)
    width, height = spec.size_px
    planks = int(np.ceil(height / spec.plank_px))
    tone = 1.0 + 0.12 * rng.standard_normal(planks).astype(np.float32)
    plank_of_row = np.arange(height) // spec.plank_px
    # Grain: noise stretched 16x along u.
    grain = np.asarray(
        Image.fromarray(value_noise(rng, height, max(2, width // 16), 3)).resize((width, height), Image.Resampling.BICUBIC)
    )
    image = _solid(spec.color, height, width) * tone[plank_of_row][:, None, None]
    image *= (1.0 + 0.10 * grain)[:, :, None]
    seam = (np.arange(height) % spec.plank_px) == 0
    image[seam] *= 0.55
    # Staggered butt joints.
    offsets = rng.integers(0, width, size=planks)
    for p in range(planks):
        rows = slice(p * spec.plank_px, min(height, (p + 1) * spec.plank_px))
        image[rows, offsets[p] : offsets[p] + 1] *= 0.55
    return image


def _vivid(rng: np.random.Generator) -> np.ndarray:
    hue, sat, val = rng.random(), rng.uniform(0.5, 0.95), rng.uniform(0.55, 0.95)
    return np.asarray(colorsys.hsv_to_rgb(hue, sat, val), dtype=np.float32)


def _make_products(spec: Products) -> np.ndarray:
    rng = np.random.default_rng(spec.seed)
    height, width, edge = spec.height_px, spec.width_px, spec.edge_px
    image = _solid((0.12, 0.12, 0.13), height, width)  # the dark shelf back between packages
    shelf_top = height - edge
    x = 0
    while x < width:
        w = int(rng.integers(spec.facing_px[0], spec.facing_px[1] + 1))
        w = min(w, width - x)
        if width - (x + w) < spec.facing_px[0]:  # last facing absorbs the remainder
            w = width - x
        h = int(rng.integers(int(0.55 * shelf_top), shelf_top - 2))
        top = shelf_top - h
        base = np.asarray(spec.palette[rng.integers(len(spec.palette))], np.float32) if spec.palette else _vivid(rng)
        package = _solid(tuple(base), h, w - 1)
        band_y = int(rng.integers(0, max(1, h // 3)))
        band_h = max(2, h // 8)
        package[band_y : band_y + band_h] = _vivid(rng)
        # Photo crop in the middle of the label.
        pw, ph = max(2, (w - 1) * 2 // 3), max(2, h // 3)
        photo = load_photo(spec.photos[int(rng.integers(len(spec.photos)))])
        py, px = int(rng.integers(0, photo.shape[0] // 2)), int(rng.integers(0, photo.shape[1] // 2))
        crop = _fit(photo[py : py + photo.shape[0] // 2, px : px + photo.shape[1] // 2], pw, ph)
        y0, x0 = min(h - ph, band_y + band_h + 1), (w - 1 - pw) // 2
        package[y0 : y0 + ph, x0 : x0 + pw] = crop
        # Top-lit package: slightly darker towards the bottom.
        package *= np.linspace(1.05, 0.85, h, dtype=np.float32)[:, None, None]
        image[top:shelf_top, x : x + w - 1] = package
        # Price tag on the shelf edge.
        tag_w = min(w - 2, 12)
        if tag_w > 2:
            image[shelf_top:, x : x + w] = (0.78, 0.78, 0.80)
            image[shelf_top + 2 : height - 2, x + 1 : x + 1 + tag_w] = (0.97, 0.95, 0.55)
            digits = rng.integers(0, 2, size=tag_w - 2).astype(bool)
            image[shelf_top + 4 : height - 4, x + 2 : x + tag_w][:, digits] = (0.1, 0.1, 0.1)
        else:
            image[shelf_top:, x : x + w] = (0.78, 0.78, 0.80)
        x += w
    image[shelf_top] = (0.35, 0.35, 0.37)  # edge highlight line
    return image


def _make_cartons(spec: Cartons) -> np.ndarray:
    rng = np.random.default_rng(spec.seed)
    width, height = spec.size_px
    image = _solid(spec.color, height, width) * (1.0 + 0.08 * value_noise(rng, height, width, 12))[:, :, None]
    # Flaps seam and tape across the middle.
    tape_h = max(2, height // 10)
    mid = height // 3
    image[mid : mid + tape_h] = np.asarray(spec.color, np.float32) * 1.25
    # Label with printed text from the scikit-image "text" sample.
    lw, lh = width // 3, height // 4
    lx, ly = int(rng.integers(2, width - lw - 2)), int(rng.integers(mid + tape_h + 2, height - lh - 2))
    text = _fit(load_photo("text"), lw, lh)
    image[ly : ly + lh, lx : lx + lw] = 0.15 + 0.8 * text
    # "This side up" arrows.
    ax, ay = int(rng.integers(2, max(3, width // 2 - 10))), 3
    for k in range(2):
        for r in range(8):
            c0 = ax + k * 10 + 4 - r // 2
            image[ay + r, c0 : c0 + 1 + r] = (0.15, 0.12, 0.1)
    # Dark gaps between neighbouring cartons.
    image[:2] *= 0.4
    image[:, :2] *= 0.4
    return image


_MAKERS = {
    Photo: _make_photo,
    Checker: _make_checker,
    Stripes: _make_stripes,
    Noise: _make_noise,
    Tiles: _make_tiles,
    Wood: _make_wood,
    Products: _make_products,
    Cartons: _make_cartons,
}


# ---------------------------------------------------------------------------------------------
# Mipmapped atlas


def mip_pyramid(image: np.ndarray, max_levels: int = MAX_LEVELS) -> list[np.ndarray]:
    """Levels of a (H, W, 3) uint8 image, each half the size (2x2 box filter, edge repeated)."""
    levels = [image]
    current = image.astype(np.float32)
    while len(levels) < max_levels and max(current.shape[:2]) > 1:
        h, w = current.shape[:2]
        if h % 2 or w % 2:
            current = np.pad(current, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
        current = 0.25 * (current[0::2, 0::2] + current[1::2, 0::2] + current[0::2, 1::2] + current[1::2, 1::2])
        levels.append(np.clip(np.rint(current), 0, 255).astype(np.uint8))
    return levels


@dataclass(frozen=True, eq=False)
class TextureAtlas:
    """The mipmaps of T textures packed into one texel array.

    texels: (N, 3) uint8. For texture i and level l (tables of shape (T, MAX_LEVELS)):
    offset (first texel, row-major), width, height (texels), u_scale / v_scale (texels per metre).
    levels: (T,) number of levels; texel_m: (T,) float32 level-0 texel size in metres.
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    u_scale: np.ndarray
    v_scale: np.ndarray
    levels: np.ndarray
    texel_m: np.ndarray

    @classmethod
    def build(cls, specs: Sequence[TextureSpec]) -> TextureAtlas:
        n = len(specs)
        offset = np.zeros((n, MAX_LEVELS), np.int64)
        width = np.ones((n, MAX_LEVELS), np.int64)
        height = np.ones((n, MAX_LEVELS), np.int64)
        u_scale = np.ones((n, MAX_LEVELS), np.float32)
        v_scale = np.ones((n, MAX_LEVELS), np.float32)
        levels = np.zeros(n, np.int64)
        chunks, total = [], 0
        for i, spec in enumerate(specs):
            if spec.texel_m <= 0:
                raise ValueError(f"texture {i}: texel_m must be positive, got {spec.texel_m}")
            pyramid = mip_pyramid(texture_image(spec))
            h0, w0 = pyramid[0].shape[:2]
            levels[i] = len(pyramid)
            for level, image in enumerate(pyramid):
                h, w = image.shape[:2]
                offset[i, level], width[i, level], height[i, level] = total, w, h
                u_scale[i, level] = w / (w0 * spec.texel_m)
                v_scale[i, level] = h / (h0 * spec.texel_m)
                chunks.append(image.reshape(-1, 3))
                total += h * w
            # Unused table entries repeat the coarsest level, so a clamped lookup stays valid.
            last = len(pyramid) - 1
            for table in (offset, width, height, u_scale, v_scale):
                table[i, len(pyramid) :] = table[i, last]
        return cls(
            texels=np.concatenate(chunks) if chunks else np.zeros((0, 3), np.uint8),
            offset=offset,
            width=width,
            height=height,
            u_scale=u_scale,
            v_scale=v_scale,
            levels=levels,
            texel_m=np.asarray([s.texel_m for s in specs], np.float32),
        )

    def sample(self, texture: np.ndarray, u_m: np.ndarray, v_m: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """(P, 3) float32 colours (0-255), nearest texel at the level matching the footprint.

        texture: (P,) int texture ids. u_m, v_m: (P,) surface coordinates in metres (wrapped).
        footprint_m: (P,) size of the pixel on the surface in metres.
        """
        ratio = np.maximum(footprint_m / self._texel_m[texture], np.float32(1e-6))
        level = np.floor(np.log2(ratio) + np.float32(0.5)).astype(np.int32)
        np.clip(level, 0, self._top_level[texture], out=level)
        key = texture.astype(np.int32) * MAX_LEVELS + level
        width, height = self._width[key], self._height[key]
        iu = np.floor(u_m * self._u_scale[key]).astype(np.int32) % width
        iv = np.floor(v_m * self._v_scale[key]).astype(np.int32) % height
        return self.texels[self._offset[key] + iv.astype(np.int64) * width + iu].astype(np.float32)

    def __post_init__(self) -> None:
        # Flat lookup tables in the dtypes sample() computes with.
        object.__setattr__(self, "_texel_m", self.texel_m.astype(np.float32))
        object.__setattr__(self, "_top_level", (self.levels - 1).astype(np.int32))
        object.__setattr__(self, "_width", self.width.reshape(-1).astype(np.int32))
        object.__setattr__(self, "_height", self.height.reshape(-1).astype(np.int32))
        object.__setattr__(self, "_u_scale", self.u_scale.reshape(-1).astype(np.float32))
        object.__setattr__(self, "_v_scale", self.v_scale.reshape(-1).astype(np.float32))
        object.__setattr__(self, "_offset", self.offset.reshape(-1).astype(np.int64))
