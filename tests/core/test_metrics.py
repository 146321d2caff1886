import numpy as np
import pytest

from larpose import metrics


def test_pose_errors_hand_computed_with_sign_flip_and_failures():
    t_gt = np.zeros((3, 3))
    q_gt = np.tile([1.0, 0, 0, 0], (3, 1))
    half = np.sqrt(0.5)
    t_est = np.array([[0.0, 3, 4], [0.1, 0, 0], [np.nan, 0, 0]])
    # frame 0: -q (same rotation); frame 1: 90 degrees about z; frame 2: failed
    q_est = np.array([[-1.0, 0, 0, 0], [half, 0, 0, half], [1.0, 0, 0, 0]])
    pos, rot = metrics.pose_errors(t_est, q_est, t_gt, q_gt)
    np.testing.assert_allclose(pos[:2], [5.0, 0.1])
    np.testing.assert_allclose(rot[:2], [0.0, 90.0], atol=1e-5)
    assert pos[2] == np.inf and rot[2] == np.inf


def test_zero_quaternion_is_a_failure_not_an_exception():
    pos, rot = metrics.pose_errors(np.zeros((1, 3)), np.zeros((1, 4)), np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]))
    assert pos[0] == np.inf and rot[0] == np.inf


def test_summary_medians_and_recall_count_failures():
    pos = np.array([0.01, 0.04, 0.2, np.inf])
    rot = np.array([1.0, 6.0, 9.0, np.inf])
    s = metrics.summarize(pos, rot)
    assert s.frames == 4
    assert s.median_position_m == pytest.approx(0.12)
    assert s.median_orientation_deg == pytest.approx(7.5)
    assert s.recall == {"5cm_5deg": 0.25, "10cm_10deg": 0.5, "25cm_10deg": 0.75}


def test_rejects_nan_errors():
    with pytest.raises(ValueError, match="NaN"):
        metrics.summarize(np.array([np.nan]), np.array([1.0]))


def test_mean_of_medians_is_over_scenes_not_frames():
    scenes = np.array(["a", "a", "a", "b"])
    pos = np.array([1.0, 1.0, 1.0, 3.0])
    rot = np.array([2.0, 2.0, 2.0, 4.0])
    out = metrics.summarize_by_scene(scenes, pos, rot, scene_order=["b", "a"])
    assert list(out["scenes"]) == ["b", "a"]
    assert out["mean_of_medians"] == {"position_m": 2.0, "orientation_deg": 3.0}
    assert out["all"]["median_position_m"] == 1.0


def test_cdf_counts_infinite_errors_in_the_denominator():
    x, y = metrics.cdf(np.array([0.05, 0.15, np.inf, np.inf]), upper=0.3, points=4)
    np.testing.assert_allclose(x, [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(y, [0.0, 0.25, 0.5, 0.5])


def test_rank_correlation_matches_scipy_with_ties(rng):
    from scipy.stats import spearmanr

    a = rng.integers(0, 10, size=200).astype(float)  # many ties
    b = a + rng.normal(size=200) * 3
    assert metrics.rank_correlation(a, b) == pytest.approx(spearmanr(a, b).statistic, abs=1e-12)
    assert metrics.rank_correlation(a, -a) == pytest.approx(-1.0)
    assert np.isnan(metrics.rank_correlation(np.ones(5), np.arange(5.0)))
