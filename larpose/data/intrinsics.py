"""Pinhole camera intrinsics of a dataset, ``DIR/intrinsics.json``.

Pixel-centre convention: the pixel with integer index (u, v) has its centre at (u, v), so a
camera-frame point (X, Y, Z) projects to u = fx * X / Z + cx, v = fy * Y / Z + cy, with u in
[0, width - 1] for points inside the image. Depth PNGs store depth / depth_unit_m as uint16.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from larpose.data.json_file import read_dataset_json
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_write_json

INTRINSICS_FILE = "intrinsics.json"


@dataclass(frozen=True)
class Intrinsics:
    """Image size (px), focal lengths and principal point (px), depth PNG unit (m per count)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_unit_m: float = 0.001

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy", "depth_unit_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ValueError(f"{name} must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
            if name in ("fx", "fy", "depth_unit_m") and value <= 0:
                raise ValueError(f"{name} must be positive, got {value!r}")
            object.__setattr__(self, name, value)

    def rays_cam(self) -> np.ndarray:
        """(H, W, 3) float32 camera-frame ray directions through pixel centres, z = 1."""
        u = (np.arange(self.width, dtype=np.float32) - np.float32(self.cx)) / np.float32(self.fx)
        v = (np.arange(self.height, dtype=np.float32) - np.float32(self.cy)) / np.float32(self.fy)
        rays = np.empty((self.height, self.width, 3), dtype=np.float32)
        rays[:, :, 0] = u[None, :]
        rays[:, :, 1] = v[:, None]
        rays[:, :, 2] = 1.0
        return rays

    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (pixels)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera with the image resized to width x height (no crop).

        Pixel edges map onto pixel edges: u' + 0.5 = s (u + 0.5) with s = width / self.width,
        so fx' = s fx and cx' = s (cx + 0.5) - 0.5 (likewise for y).
        """
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=sx * (self.cx + 0.5) - 0.5,
            cy=sy * (self.cy + 0.5) - 0.5,
            depth_unit_m=self.depth_unit_m,
        )

    @classmethod
    def read(cls, path: str | Path) -> Intrinsics:
        path = Path(path)
        obj = read_dataset_json(path, "intrinsics")
        names = [f.name for f in fields(cls)]
        if not isinstance(obj, dict):
            raise DatasetFormatError(path, f"expected a JSON object with keys {names}")
        missing = [n for n in names if n not in obj and n != "depth_unit_m"]
        unknown = sorted(set(obj) - set(names))
        if missing or unknown:
            raise DatasetFormatError(path, f"missing keys {missing}, unknown keys {unknown}; expected {names}")
        try:
            return cls(**obj)
        except ValueError as exc:
            raise DatasetFormatError(path, str(exc)) from None

    def write(self, path: str | Path) -> Path:
        """Write the JSON object atomically; returns the path."""
        return atomic_write_json(path, asdict(self))

    @classmethod
    def for_dataset(cls, dataset_dir: str | Path) -> Intrinsics:
        """The intrinsics of a dataset folder, ``DIR/intrinsics.json``."""
        return cls.read(Path(dataset_dir) / INTRINSICS_FILE)


SEVEN_SCENES = Intrinsics(width=640, height=480, fx=585.0, fy=585.0, cx=320.0, cy=240.0, depth_unit_m=0.001)
"""The intrinsics commonly used for 7Scenes' Kinect images (as in the reference code)."""
