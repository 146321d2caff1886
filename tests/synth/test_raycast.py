import numpy as np
import pytest

from larpose.data.intrinsics import Intrinsics
from larpose.synth.raycast import SceneGeometry
from larpose.synth.scenes import FACES, SCENES, Box, Scene, get_scene
from larpose.synth.textures import Checker, Noise
from larpose.synth.trajectories import TrajectoryConfig, look_rotation, sample_trajectory

CAMERA = Intrinsics(width=64, height=48, fx=58.5, fy=58.5, cx=32.0, cy=24.0)


def box_room() -> Scene:
    """A 4 x 3 x 2.5 m room with one box 0.5 m deep in front of the +x wall."""
    textures = {"wall": Checker((0.9, 0.9, 0.9), (0.1, 0.1, 0.1), 8, 0.01), "box": Noise((0.5, 0.2, 0.2), 0.01, seed=1)}
    return Scene(
        name="box_room",
        size=(4.0, 3.0, 2.5),
        room=tuple((face, "wall") for face in FACES),
        boxes=(Box((2.5, 1.0, 0.0), (3.0, 2.0, 1.0), "box"),),
        textures=textures,
        lamp=(2.0, 1.5, 2.4),
    )


def geometry_of(scene: Scene) -> SceneGeometry:
    return SceneGeometry(scene, {name: i for i, name in enumerate(scene.texture_names)})


def looking_along_x(center) -> np.ndarray:
    world_from_cam = np.eye(4)
    world_from_cam[:3, :3] = look_rotation(np.array([[1.0, 0.0, 0.0]]), np.zeros(1))[0]
    world_from_cam[:3, 3] = center
    return world_from_cam


def test_depth_is_the_analytic_distance_to_a_wall_and_a_box():
    geometry = geometry_of(box_room())
    depth, face, *_ = geometry.cast_image(looking_along_x([1.0, 1.5, 1.25]), CAMERA, CAMERA.rays_cam())
    rays = CAMERA.rays_cam()
    xc, yc = rays[:, :, 0], rays[:, :, 1]
    # Camera x is world -y, camera y is world -z: a pixel's ray meets x = 2.5 at y = 1.5 - 1.5 xc, z = 1.25 - 1.5 yc.
    on_box = (np.abs(xc) < 0.32) & (yc > 0.18) & (yc < 0.8)
    on_box_top = (np.abs(xc) < 0.25) & (yc > 0.13) & (yc < 0.16)  # z = 1 at z-depth 0.25 / yc (|y - 1.5| < 0.5)
    on_wall = (np.abs(xc) < 0.48) & (np.abs(yc) < 0.4) & ((np.abs(xc) > 0.35) | (yc < 0.12))
    on_side_wall = (xc > 0.52) & (np.abs(yc) < 0.3)  # the y = 0 wall, at z-depth 1.5 / xc
    assert on_box.sum() > 100 and on_box_top.sum() > 10 and on_wall.sum() > 300 and on_side_wall.sum() > 10
    np.testing.assert_allclose(depth[on_box], 1.5, rtol=1e-6)
    np.testing.assert_allclose(depth[on_box_top], 0.25 / yc[on_box_top], rtol=1e-5)
    np.testing.assert_allclose(depth[on_wall], 3.0, rtol=1e-6)
    np.testing.assert_allclose(depth[on_side_wall], 1.5 / xc[on_side_wall], rtol=1e-5)
    assert np.all(face[on_box] == 6 + FACES.index("-x"))  # box 1, its -x face
    assert np.all(face[on_box_top] == 6 + FACES.index("+z"))
    assert np.all(face[on_wall] == FACES.index("+x"))  # room, the +x wall
    assert np.all(face[on_side_wall] == FACES.index("-y"))


def test_centre_pixel_depth_is_z_depth_not_range():
    geometry = geometry_of(box_room())
    camera = Intrinsics(width=5, height=5, fx=8.0, fy=8.0, cx=2.0, cy=2.0)
    depth, *_ = geometry.cast_image(looking_along_x([0.5, 1.5, 1.25]), camera, camera.rays_cam())
    # Above the box, the top and the central row see the +x wall at x = 4: z-depth 3.5 for every
    # pixel, although the outer pixels' ranges along their rays are longer.
    np.testing.assert_allclose(depth[[0, 2]], 3.5, rtol=1e-6)


@pytest.mark.parametrize("name", list(SCENES))
def test_culled_image_cast_equals_brute_force_ray_cast(name):
    scene = get_scene(name)
    geometry = geometry_of(scene)
    poses = sample_trajectory(scene, geometry, 40, np.random.default_rng(11), TrajectoryConfig())
    rays = CAMERA.rays_cam()
    seen = set()
    for world_from_cam in poses[::13]:
        depth, face, *_ = geometry.cast_image(world_from_cam, CAMERA, rays)
        dirs = rays.reshape(-1, 3) @ world_from_cam[:3, :3].T
        origins = np.broadcast_to(world_from_cam[:3, 3], dirs.shape)
        t_ref, face_ref = geometry.cast_rays(origins, dirs)
        np.testing.assert_array_equal(face.reshape(-1), face_ref)
        np.testing.assert_allclose(depth.reshape(-1), t_ref, rtol=1e-5)
        seen |= set(np.unique(face).tolist())
    assert len(seen) > 3  # the views are not of a single surface


def test_rays_cam_go_through_pixel_centres():
    rays = CAMERA.rays_cam()
    assert rays.shape == (48, 64, 3) and rays.dtype == np.float32
    np.testing.assert_array_equal(rays[24, 32], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(rays[0, 0], [-32 / 58.5, -24 / 58.5, 1.0], rtol=1e-6)
