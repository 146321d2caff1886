"""Vectorised ray casting of a scene: a room (inside-out box) and axis-aligned boxes, float32.

Python loops run over primitives only; every step is vectorised over rays. For images,
each box is tested only on the pixel rectangle its projection can cover (its corners and its
near-plane crossings projected), so small or off-screen boxes cost almost nothing.

Camera convention (OpenCV / 7Scenes): x right, y down, z forward; ``world_from_cam`` maps camera
coordinates to world coordinates. The camera is a ``larpose.data.intrinsics.Intrinsics``; the rays
of an image have camera-frame direction ((u - cx) / fx, (v - cy) / fy, 1) (``Intrinsics.rays_cam``),
so the ray parameter of a hit is its z-depth.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from larpose.data.intrinsics import Intrinsics
from larpose.synth.scenes import FACES, Scene

OUTWARD_NORMALS = np.array(
    [[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], dtype=np.float32
)
"""(6, 3) outward normal of each face, FACES order."""

NEAR_M = 1e-3
"""Hits closer than this to the camera centre are ignored."""

_BOX_EDGES = np.array(
    [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]]
)
"""The 12 edges of a box between corners indexed by bits (x, y, z) = (i & 1, i >> 1 & 1, i >> 2 & 1)."""


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    """1 / d with exact zeros replaced by a tiny value (no inf, so no 0 * inf = nan later)."""
    tiny = np.float32(1e-20)
    return np.float32(1.0) / np.where(np.abs(d) < tiny, np.where(d < 0, -tiny, tiny), d)


class SceneGeometry:
    """A scene compiled to arrays. Primitive 0 is the room, 1..B the boxes; face id = 6 * prim + face.

    box_lo, box_hi: (B, 3) float32 m. Per face id (F = 6 (B + 1)): face_texture (F,) int64 index into
    `texture_ids`; face_normal (F, 3) float32 unit normal of the visible side; face_u, face_v (F, 4)
    float32 affine maps of a surface point p to texture coordinates in metres, u = face_u[:3] . p +
    face_u[3]. On vertical faces u runs to the viewer's right and v downwards from the face's top
    edge, so photos appear upright and unmirrored.
    """

    def __init__(self, scene: Scene, texture_ids: Mapping[str, int]):
        self.scene = scene
        self.room_hi = np.asarray(scene.size, dtype=np.float32)
        self.box_lo = np.asarray([b.lo for b in scene.boxes], dtype=np.float32).reshape(-1, 3)
        self.box_hi = np.asarray([b.hi for b in scene.boxes], dtype=np.float32).reshape(-1, 3)
        faces_tex, normals, us, vs = [], [], [], []
        prims = [(np.zeros(3), np.asarray(scene.size, np.float64), scene.room_texture, -1.0)]
        prims += [(np.asarray(b.lo, np.float64), np.asarray(b.hi, np.float64), b.face_texture, 1.0) for b in scene.boxes]
        for lo, hi, texture_of, visible_side in prims:
            for f, face in enumerate(FACES):
                faces_tex.append(texture_ids[texture_of(face)])
                n = OUTWARD_NORMALS[f].astype(np.float64) * visible_side
                normals.append(n)
                u, v = _face_uv(f, n, lo, hi)
                us.append(u)
                vs.append(v)
        self.face_texture = np.asarray(faces_tex, dtype=np.int64)
        self.face_normal = np.asarray(normals, dtype=np.float32)
        self.face_u = np.asarray(us, dtype=np.float32)
        self.face_v = np.asarray(vs, dtype=np.float32)

    @property
    def num_boxes(self) -> int:
        return len(self.box_lo)

    def cast_rays(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hits of N rays from origins (N, 3) inside the room along dirs (N, 3), world frame.

        Returns t (N,) float32, the hit point being origin + t * dir, and face id (N,) int64.
        """
        o = np.asarray(origins, dtype=np.float32).reshape(-1, 3)
        d = np.asarray(dirs, dtype=np.float32).reshape(-1, 3)
        inv = [_safe_inverse(d[:, k]) for k in range(3)]
        t, face = self._room_exit([o[:, k] for k in range(3)], [d[:, k] for k in range(3)], inv)
        for b in range(self.num_boxes):
            rel_lo = [self.box_lo[b, k] - o[:, k] for k in range(3)]
            rel_hi = [self.box_hi[b, k] - o[:, k] for k in range(3)]
            _box_update(rel_lo, rel_hi, inv, t, face, 6 * (b + 1))
        return t, face

    def cast_image(self, world_from_cam: np.ndarray, camera: Intrinsics, rays_cam: np.ndarray) -> tuple[np.ndarray, ...]:
        """Ray-cast one image from a camera inside the room.

        world_from_cam: (4, 4). rays_cam: (H, W, 3) from camera.rays_cam().
        Returns depth (H, W) float32 z-depth in metres, face (H, W) int64 face ids and the world-frame
        ray directions dx, dy, dz, each (H, W) float32.
        """
        m = np.asarray(world_from_cam, dtype=np.float64)
        rot = m[:3, :3].astype(np.float32)
        origin = m[:3, 3].astype(np.float32)
        x, y = rays_cam[:, :, 0], rays_cam[:, :, 1]  # camera z is 1
        d = [rot[k, 0] * x + rot[k, 1] * y + rot[k, 2] for k in range(3)]  # no BLAS: cheaper at this size
        inv = [_safe_inverse(dk) for dk in d]
        depth, face = self._room_exit([origin[k] for k in range(3)], d, inv)
        rects = self._box_rects(m, camera)
        for b, (v0, v1, u0, u1) in enumerate(rects):
            if v0 >= v1 or u0 >= u1:
                continue
            window = (slice(v0, v1), slice(u0, u1))
            rel_lo = [self.box_lo[b, k] - origin[k] for k in range(3)]
            rel_hi = [self.box_hi[b, k] - origin[k] for k in range(3)]
            _box_update(rel_lo, rel_hi, [ik[window] for ik in inv], depth[window], face[window], 6 * (b + 1))
        return depth, face, d[0], d[1], d[2]

    def _room_exit(self, o: list, d: list, inv: list) -> tuple[np.ndarray, np.ndarray]:
        """Distance to and face id of the room wall each ray leaves through (origins inside)."""
        best, face = None, None
        for k in range(3):
            positive = inv[k] > 0  # the sign the inverse was built with, also for d == 0
            t_k = np.where(positive, self.room_hi[k] - o[k], -o[k]) * inv[k]
            face_k = 2 * k + positive.astype(np.int64)
            if best is None:
                best, face = t_k.astype(np.float32), face_k
            else:
                closer = t_k < best
                best = np.where(closer, t_k, best)
                face = np.where(closer, face_k, face)
        return best, face

    def _box_rects(self, world_from_cam: np.ndarray, camera: Intrinsics) -> np.ndarray:
        """(B, 4) int pixel windows (v0, v1, u0, u1), end exclusive, that can see each box."""
        if self.num_boxes == 0:
            return np.zeros((0, 4), dtype=np.int64)
        bits = np.arange(8)
        corners = np.where(
            np.stack([bits & 1, bits >> 1 & 1, bits >> 2 & 1], axis=-1)[None].astype(bool),
            self.box_hi[:, None, :].astype(np.float64),
            self.box_lo[:, None, :].astype(np.float64),
        )  # (B, 8, 3) world
        cam = (corners - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]  # (B, 8, 3) camera frame
        a, b = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]  # (B, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        crosses = (za - NEAR_M) * (zb - NEAR_M) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(crosses, (NEAR_M - za) / np.where(crosses, zb - za, 1.0), 0.0)
        cut = a + s[..., None] * (b - a)
        points = np.concatenate([cam, cut], axis=1)  # (B, 20, 3)
        valid = np.concatenate([cam[..., 2] >= NEAR_M, crosses], axis=1)
        z = np.where(valid, points[..., 2], 1.0)
        u = camera.fx * points[..., 0] / z + camera.cx
        v = camera.fy * points[..., 1] / z + camera.cy
        big = np.float64(1e9)
        u_min = np.where(valid, u, big).min(axis=1)
        u_max = np.where(valid, u, -big).max(axis=1)
        v_min = np.where(valid, v, big).min(axis=1)
        v_max = np.where(valid, v, -big).max(axis=1)
        rects = np.stack(
            [
                np.clip(np.floor(v_min) - 1, 0, camera.height),
                np.clip(np.floor(v_max) + 2, 0, camera.height),
                np.clip(np.floor(u_min) - 1, 0, camera.width),
                np.clip(np.floor(u_max) + 2, 0, camera.width),
            ],
            axis=1,
        ).astype(np.int64)
        rects[~valid.any(axis=1)] = 0
        return rects


def _box_update(rel_lo: list, rel_hi: list, inv: list, t: np.ndarray, face: np.ndarray, face_base: int) -> None:
    """Slab test of rays against one box; writes nearer entry hits into t and face in place.

    rel_lo, rel_hi: box corners minus ray origins per axis (scalars or arrays). inv: 1 / direction
    per axis, arrays of t's shape (views allowed: the writes go through).
    """
    t_min = []
    t_near, t_far = None, None
    for k in range(3):
        t1 = rel_lo[k] * inv[k]
        t2 = rel_hi[k] * inv[k]
        lo_k = np.minimum(t1, t2)
        hi_k = np.maximum(t1, t2)
        t_min.append(lo_k)
        t_near = lo_k if t_near is None else np.maximum(t_near, lo_k)
        t_far = hi_k if t_far is None else np.minimum(t_far, hi_k)
    hit = (t_near <= t_far) & (t_near > NEAR_M) & (t_near < t)
    if not hit.any():
        return
    # The entry face is on the axis whose slab was entered last; from below when the ray goes up.
    local = np.where(
        t_near == t_min[0],
        (inv[0] < 0).astype(np.int64),
        np.where(t_near == t_min[1], 2 + (inv[1] < 0), 4 + (inv[2] < 0)),
    )
    np.copyto(t, t_near, where=hit)
    np.copyto(face, face_base + local, where=hit)


def _face_uv(f: int, normal: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Affine texture maps (u, v), each (4,), of face f of box lo..hi seen from side `normal`."""
    axis = f // 2
    if axis == 2:  # floor, ceiling, box tops and bottoms: u along x, v along y
        return np.array([1.0, 0.0, 0.0, -lo[0]]), np.array([0.0, 1.0, 0.0, -lo[1]])
    u_dir = np.cross([0.0, 0.0, 1.0], normal)  # the viewer's right
    k = int(np.argmax(np.abs(u_dir)))
    start = lo[k] if u_dir[k] > 0 else -hi[k]
    u = np.array([*u_dir, -start])
    v = np.array([0.0, 0.0, -1.0, hi[2]])
    return u, v
