"""Shading of the rendered frames: per-sequence lighting and the frame renderer (albedo from the
texture atlas, ambient + directional + lamp light, exposure, vignetting, blur, sensor noise)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from larpose.data.intrinsics import Intrinsics
from larpose.synth.raycast import SceneGeometry
from larpose.synth.scenes import Scene
from larpose.synth.textures import TextureAtlas


@dataclass(frozen=True)
class Lighting:
    """Illumination of one sequence: shade = ambient + directional * max(0, n . sun) + lamp term.

    color: RGB multipliers (colour temperature); gain: overall exposure; sun: (3,) unit vector
    towards the directional light; lamp: strength of the scene's point lamp.
    """

    gain: float = 1.0
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sun: tuple[float, float, float] = (0.3, 0.5, 0.812404)
    ambient: float = 0.6
    directional: float = 0.3
    lamp: float = 0.35


NEUTRAL_LIGHTING = Lighting()


def sample_lighting(rng: np.random.Generator) -> Lighting:
    """Random indoor lighting: warm to cool white, dimmer or brighter, light from anywhere above."""
    warmth = rng.uniform(-1.0, 1.0)  # -1 cool daylight .. +1 warm tungsten
    color = (1.0 + 0.12 * warmth, 1.0, 1.0 - 0.15 * warmth)
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(np.radians(25), np.radians(75))
    sun = (np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation))
    return Lighting(
        gain=float(rng.uniform(0.75, 1.2)),
        color=tuple(float(c) for c in color),
        sun=tuple(float(s) for s in sun),
        ambient=float(rng.uniform(0.45, 0.7)),
        directional=float(rng.uniform(0.15, 0.4)),
        lamp=float(rng.uniform(0.0, 0.6)),
    )

class SceneRenderer:
    """Renders colour and depth of one scene at one resolution (textures built once)."""

    def __init__(self, scene: Scene, camera: Intrinsics):
        self.scene = scene
        self.camera = camera
        texture_ids = {name: i for i, name in enumerate(scene.texture_names)}
        self.geometry = SceneGeometry(scene, texture_ids)
        self.atlas = TextureAtlas.build([scene.textures[name] for name in scene.texture_names])
        self.rays_cam = camera.rays_cam()
        x = self.rays_cam[:, :, 0] * camera.fx / max(camera.cx, 1.0)
        y = self.rays_cam[:, :, 1] * camera.fy / max(camera.cy, 1.0)
        self._radius2 = ((x * x + y * y) / 2).astype(np.float32)  # 0 at the centre, 1 in the corners
        self._ray_len = np.sqrt((self.rays_cam**2).sum(axis=2)).reshape(-1)
        self._focal = np.float32(0.5 * (camera.fx + camera.fy))
        self._lamp = np.asarray(scene.lamp, dtype=np.float32)
        g = self.geometry
        self._face_tables = tuple(np.ascontiguousarray(t.T) for t in (g.face_u, g.face_v, g.face_normal))

    def render(
        self,
        world_from_cam: np.ndarray,
        lighting: Lighting = NEUTRAL_LIGHTING,
        exposure: float = 1.0,
        noise_rng: np.random.Generator | None = None,
        noise_std: float = 0.0,
        blur_sigma_px: float = 0.0,
        vignette: float = 0.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 z-depth in metres) seen from world_from_cam (4, 4)."""
        h, w = self.camera.height, self.camera.width
        depth, face, dx, dy, dz = self.geometry.cast_image(world_from_cam, self.camera, self.rays_cam)
        origin = np.asarray(world_from_cam, dtype=np.float32)[:3, 3]
        t, f = depth.reshape(-1), face.reshape(-1)
        dx, dy, dz = dx.reshape(-1), dy.reshape(-1), dz.reshape(-1)
        px, py, pz = origin[0] + t * dx, origin[1] + t * dy, origin[2] + t * dz
        g = self.geometry
        fu, fv, normal = (np.take(table, f, axis=1) for table in self._face_tables)  # (4, P), (4, P), (3, P)
        u = fu[0] * px + fu[1] * py + fu[2] * pz + fu[3]
        v = fv[0] * px + fv[1] * py + fv[2] * pz + fv[3]
        ray_len = self._ray_len  # rotations keep lengths: |d| is |ray_cam|
        cos = np.abs(normal[0] * dx + normal[1] * dy + normal[2] * dz) / ray_len
        footprint = t * ray_len / (self._focal * np.sqrt(np.maximum(cos, 0.05)))
        albedo = self.atlas.sample(g.face_texture[f], u, v, footprint)

        sun = np.asarray(lighting.sun, dtype=np.float32)
        face_shade = lighting.ambient + lighting.directional * np.maximum((g.face_normal * sun).sum(axis=1), 0.0)
        shade = face_shade[f]
        if lighting.lamp > 0:
            lx, ly, lz = self._lamp[0] - px, self._lamp[1] - py, self._lamp[2] - pz
            dist2 = lx * lx + ly * ly + lz * lz
            facing = (normal[0] * lx + normal[1] * ly + normal[2] * lz) / np.sqrt(dist2 + 1e-6)
            shade = shade + np.float32(lighting.lamp) * np.maximum(facing, 0.0) * (4.0 / (4.0 + dist2))
        gain = np.asarray(lighting.color, dtype=np.float32) * np.float32(lighting.gain * exposure)
        rgb = (albedo * shade[:, None] * gain).reshape(h, w, 3)
        if vignette > 0:
            rgb *= (1.0 - np.float32(vignette) * self._radius2)[:, :, None]
        if blur_sigma_px > 0:
            rgb = gaussian_blur(rgb, blur_sigma_px)
        if noise_std > 0:
            if noise_rng is None:
                raise ValueError("noise_std > 0 needs a noise_rng")
            rgb += noise_rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(noise_std)
        return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth


def gaussian_blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur of (H, W, C) float32, edges repeated."""
    radius = max(1, round(2 * sigma_px))
    weights = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_px) ** 2).astype(np.float32)
    weights /= weights.sum()
    for axis in (0, 1):
        pad = [(0, 0)] * image.ndim
        pad[axis] = (radius, radius)
        padded = np.pad(image, pad, mode="edge")
        n = image.shape[axis]
        out = np.zeros_like(image)
        for i, weight in enumerate(weights):
            out += weight * (padded[i : i + n] if axis == 0 else padded[:, i : i + n])
        image = out
    return image
