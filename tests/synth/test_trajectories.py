import numpy as np
import pytest

from larpose.pose import rigidity_error
from larpose.synth.raycast import SceneGeometry
from larpose.synth.scenes import SCENES, get_scene
from larpose.synth.trajectories import (
    TrajectoryConfig,
    catmull_rom,
    clearance,
    ground_height,
    look_rotation,
    sample_trajectory,
)

CONFIG = TrajectoryConfig()


def trajectory(name, seed, n=120):
    scene = get_scene(name)
    geometry = SceneGeometry(scene, {t: i for i, t in enumerate(scene.texture_names)})
    return scene, sample_trajectory(scene, geometry, n, np.random.default_rng(seed), CONFIG)


def test_convention_camera_x_right_y_down_z_forward():
    rot = look_rotation(np.array([[1.0, 0.0, 0.0]]), np.zeros(1))[0]
    # Looking along world +x with world z up: right is world -y, down is world -z.
    np.testing.assert_array_equal(rot, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]])
    rolled = look_rotation(np.array([[1.0, 0.0, 0.0]]), np.array([np.pi / 2]))[0]
    np.testing.assert_allclose(rolled[:, 2], [1, 0, 0], atol=1e-12)  # roll keeps the optical axis
    np.testing.assert_allclose(rolled[:, 0], [0, 0, -1], atol=1e-12)


@pytest.mark.parametrize("name", list(SCENES))
def test_trajectories_are_rigid_smooth_and_inside_free_space(name):
    scene, poses = trajectory(name, seed=3)
    assert poses.shape == (120, 4, 4)
    assert rigidity_error(poses).max() < 1e-9
    centers = poses[:, :3, 3]
    assert clearance(scene, centers).min() >= CONFIG.clearance_m
    above_floor = centers[:, 2] - ground_height(scene, centers[:, :2])
    assert above_floor.min() > 1.0 and above_floor.max() < 2.0
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    assert 0.5 * CONFIG.step_m < steps.mean() < 1.5 * CONFIG.step_m and steps.max() < 4 * CONFIG.step_m
    forward = poses[:, :3, 2]
    turn_deg = np.degrees(np.arccos(np.clip((forward[1:] * forward[:-1]).sum(axis=1), -1, 1)))
    assert turn_deg.max() <= CONFIG.max_turn_deg
    down = poses[:, :3, 1]
    assert (down[:, 2] < -0.5).all()  # upright handheld camera: image y points roughly down


def test_trajectories_are_deterministic_per_generator_and_differ_between_seeds():
    _, a = trajectory("cafe", seed=1, n=30)
    _, again = trajectory("cafe", seed=1, n=30)
    _, b = trajectory("cafe", seed=2, n=30)
    np.testing.assert_array_equal(a, again)
    assert np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1).min() > 0.01


def test_stairs_trajectories_climb_over_many_seeds():
    heights = [trajectory("stairs", seed=s, n=250)[1][:, 2, 3] for s in range(6)]
    assert max(h.max() - h.min() for h in heights) > 1.0  # some sequence walks up or down the stairs


def test_catmull_rom_passes_through_its_control_points():
    points = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 1.0], [4.0, 4.0]])
    curve = catmull_rom(points, 10)
    assert curve.shape == (31, 2)
    np.testing.assert_allclose(curve[::10], points, atol=1e-12)
