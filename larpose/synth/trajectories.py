"""Handheld-like camera trajectories through a scene's free space.

A trajectory walks through random waypoints of the room (a smooth Catmull-Rom spline, resampled
at a varying walking speed), carries the camera 1.2-1.8 m above the floor it stands on (steps
and landings included), and looks at random targets in the room with a little roll and a
smooth hand shake. Every camera keeps `clearance_m` from walls, ceiling and boxes, and its
optical axis sees at least `min_view_m` of free space, so frames are not pressed against a wall.
All randomness comes from the generator passed in: train and test sequences use different
generators and so follow different paths over the same space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from larpose.synth.raycast import SceneGeometry
from larpose.synth.scenes import Scene


@dataclass(frozen=True)
class TrajectoryConfig:
    """Motion model. Lengths in metres, angles in degrees, per frame where it says so."""

    step_m: float = 0.02
    """Mean camera travel between frames (walking slowly at 30 fps is about 2 cm per frame)."""
    eye_height_m: tuple[float, float] = (1.2, 1.8)
    clearance_m: float = 0.35
    min_view_m: float = 0.6
    max_turn_deg: float = 3.0
    """Largest change of viewing direction between consecutive frames."""
    waypoint_gap_m: tuple[float, float] = (1.0, 2.5)
    target_distance_m: float = 1.0
    pitch_deg: tuple[float, float] = (-35.0, 10.0)
    roll_deg: float = 4.0
    shake_deg: float = 0.8
    shake_m: float = 0.004
    speed_variation: float = 0.35
    max_attempts: int = 200


class TrajectoryError(RuntimeError):
    """No valid trajectory was found in the allowed number of attempts."""


def ground_height(scene: Scene, xy: np.ndarray) -> np.ndarray:
    """(N,) floor height (m) under points xy (N, 2): the highest walkable box top, else 0."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    height = np.zeros(len(xy))
    for box in scene.boxes:
        if not box.walkable:
            continue
        inside = (
            (xy[:, 0] >= box.lo[0]) & (xy[:, 0] <= box.hi[0]) & (xy[:, 1] >= box.lo[1]) & (xy[:, 1] <= box.hi[1])
        )
        height = np.where(inside, np.maximum(height, box.hi[2]), height)
    return height


def clearance(scene: Scene, points: np.ndarray) -> np.ndarray:
    """(N,) distance (m) from points (N, 3) to the nearest box or room surface (negative outside)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(scene.size)
    best = np.minimum(p, size - p).min(axis=1)
    if scene.boxes:
        lo = np.asarray([b.lo for b in scene.boxes])[None]
        hi = np.asarray([b.hi for b in scene.boxes])[None]
        gap = np.maximum(np.maximum(lo - p[:, None], p[:, None] - hi), 0.0)  # (N, B, 3)
        best = np.minimum(best, np.linalg.norm(gap, axis=-1).min(axis=1))
    return best


def catmull_rom(points: np.ndarray, samples_per_segment: int) -> np.ndarray:
    """Uniform Catmull-Rom curve through points (K, D), K >= 2; returns ((K-1) * s + 1, D)."""
    p = np.asarray(points, dtype=np.float64)
    padded = np.concatenate([2 * p[:1] - p[1:2], p, 2 * p[-1:] - p[-2:-1]])
    s = np.linspace(0.0, 1.0, samples_per_segment, endpoint=False)[:, None]
    s2, s3 = s * s, s * s * s
    out = []
    for i in range(len(p) - 1):
        p0, p1, p2, p3 = padded[i], padded[i + 1], padded[i + 2], padded[i + 3]
        out.append(
            0.5 * ((2 * p1) + (-p0 + p2) * s + (2 * p0 - 5 * p1 + 4 * p2 - p3) * s2 + (-p0 + 3 * p1 - 3 * p2 + p3) * s3)
        )
    out.append(p[-1:])
    return np.concatenate(out)


def smooth_noise(rng: np.random.Generator, n: int, sigma_frames: float) -> np.ndarray:
    """(n,) Gaussian-smoothed white noise with unit standard deviation."""
    radius = max(1, int(3 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= kernel.sum()
    white = rng.standard_normal(n + 2 * radius)
    smooth = np.convolve(white, kernel, mode="valid")
    return smooth / max(float(np.sqrt((kernel**2).sum())), 1e-12)


def look_rotation(forward: np.ndarray, roll_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 3) world_from_cam rotations: camera z along forward (N, 3), x right, y down, rolled.

    The camera's x axis is horizontal before the roll (world z is up); forward must not be vertical.
    """
    f = forward / np.linalg.norm(forward, axis=-1, keepdims=True)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(f, right)
    base = np.stack([right, down, f], axis=-1)  # columns = camera axes in world
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    roll = np.zeros((len(f), 3, 3))
    roll[:, 0, 0], roll[:, 0, 1], roll[:, 1, 0], roll[:, 1, 1], roll[:, 2, 2] = c, -s, s, c, 1.0
    return base @ roll


def sample_trajectory(
    scene: Scene, geometry: SceneGeometry, n_frames: int, rng: np.random.Generator, config: TrajectoryConfig
) -> np.ndarray:
    """(n_frames, 4, 4) float64 world_from_cam poses of one handheld sequence."""
    if n_frames < 1:
        raise ValueError(f"n_frames must be positive, got {n_frames}")
    for _ in range(config.max_attempts):
        poses = _attempt(scene, geometry, n_frames, rng, config)
        if poses is not None:
            return poses
    raise TrajectoryError(f"scene {scene.name}: no valid trajectory in {config.max_attempts} attempts")


def _attempt(
    scene: Scene, geometry: SceneGeometry, n: int, rng: np.random.Generator, cfg: TrajectoryConfig
) -> np.ndarray | None:
    speed = 1.0 + cfg.speed_variation * smooth_noise(rng, n, 20.0)
    speed = np.maximum(speed, 0.3)
    arc = np.concatenate([[0.0], np.cumsum(speed[:-1])]) * cfg.step_m  # (n,) distance walked
    waypoints = _waypoints(scene, rng, cfg, needed_m=arc[-1])
    if waypoints is None:
        return None
    k = len(waypoints)
    eye = rng.uniform(*cfg.eye_height_m, size=k)
    targets = _targets(scene, rng, cfg, waypoints, eye)
    if targets is None:
        return None

    dense = 40
    curve = catmull_rom(np.concatenate([waypoints, eye[:, None], targets], axis=1), dense)
    chord = np.linalg.norm(np.diff(curve[:, :2], axis=0), axis=1)
    length = np.concatenate([[0.0], np.cumsum(chord)])
    if length[-1] < arc[-1]:
        return None
    frames = np.stack([np.interp(arc, length, curve[:, j]) for j in range(curve.shape[1])], axis=1)
    xy, eye_n, target_n = frames[:, :2], frames[:, 2], frames[:, 3:]

    # Floor height along the walk, smoothed over about half a metre so steps become a slope.
    floor = ground_height(scene, xy)
    sigma = max(1.0, 0.25 / cfg.step_m)
    radius = int(3 * sigma)
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel /= kernel.sum()
    floor = np.convolve(np.pad(floor, radius, mode="edge"), kernel, mode="valid")
    shake = np.stack([smooth_noise(rng, n, 6.0) for _ in range(3)], axis=1) * cfg.shake_m
    centers = np.concatenate([xy, (floor + eye_n)[:, None]], axis=1) + shake

    forward = target_n - centers
    horizontal = np.linalg.norm(forward[:, :2], axis=1)
    if horizontal.min() < 0.3:
        return None
    yaw = np.arctan2(forward[:, 1], forward[:, 0])
    pitch = np.arctan2(forward[:, 2], horizontal)
    pitch = np.clip(pitch, *np.radians(cfg.pitch_deg))
    yaw += np.radians(cfg.shake_deg) * smooth_noise(rng, n, 8.0)
    pitch += np.radians(cfg.shake_deg) * smooth_noise(rng, n, 8.0)
    roll = np.radians(cfg.roll_deg) * smooth_noise(rng, n, 40.0) + np.radians(cfg.shake_deg) * smooth_noise(rng, n, 8.0)
    look = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    if n > 1 and np.degrees(np.arccos(np.clip((look[1:] * look[:-1]).sum(axis=1), -1, 1))).max() > cfg.max_turn_deg:
        return None
    rot = look_rotation(look, roll)

    if clearance(scene, centers).min() < cfg.clearance_m:
        return None
    view, _ = geometry.cast_rays(centers, look)
    if view.min() < cfg.min_view_m:
        return None
    poses = np.zeros((n, 4, 4))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = centers
    poses[:, 3, 3] = 1.0
    return poses


def _free(scene: Scene, xy: np.ndarray, eye: float, cfg: TrajectoryConfig) -> np.ndarray:
    """(N,) whether a camera at xy (N, 2), `eye` metres above the floor there, keeps its clearance."""
    z = ground_height(scene, xy) + eye
    return clearance(scene, np.concatenate([xy, z[:, None]], axis=1)) >= cfg.clearance_m


def _waypoints(scene: Scene, rng: np.random.Generator, cfg: TrajectoryConfig, needed_m: float) -> np.ndarray | None:
    """(K, 2) waypoints, each straight leg free, until their polyline exceeds needed_m (K >= 3)."""
    size = np.asarray(scene.size[:2])
    eye = float(np.mean(cfg.eye_height_m))
    for _ in range(50):
        start = rng.uniform(0, 1, size=2) * size
        if _free(scene, start[None], eye, cfg)[0]:
            break
    else:
        return None
    points, total = [start], 0.0
    while total < needed_m * 1.15 + cfg.waypoint_gap_m[1] or len(points) < 3:
        for _ in range(50):
            gap = rng.uniform(*cfg.waypoint_gap_m)
            angle = rng.uniform(0, 2 * np.pi)
            candidate = points[-1] + gap * np.array([np.cos(angle), np.sin(angle)])
            leg = points[-1] + np.linspace(0, 1, max(2, int(gap / 0.05)))[:, None] * (candidate - points[-1])
            if np.all((candidate > 0) & (candidate < size)) and _free(scene, leg, eye, cfg).all():
                points.append(candidate)
                total += gap
                break
        else:
            return None
    return np.asarray(points)


def _targets(
    scene: Scene, rng: np.random.Generator, cfg: TrajectoryConfig, waypoints: np.ndarray, eye: np.ndarray
) -> np.ndarray | None:
    """(K, 3) look-at points in the room, at least target_distance_m away horizontally."""
    size = np.asarray(scene.size)
    floor = ground_height(scene, waypoints)
    out = []
    for xy, base in zip(waypoints, floor + eye):
        for _ in range(50):
            target = rng.uniform(0, 1, size=3) * size
            target[2] = base + rng.uniform(-1.3, 0.3)
            if np.linalg.norm(target[:2] - xy) >= cfg.target_distance_m:
                out.append(target)
                break
        else:
            return None
    return np.asarray(out)
