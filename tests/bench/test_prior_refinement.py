"""bench.prior_refinement and bench.oip_batch with tiny counts: they run, and their figures hold
what they claim (priors at exactly the stated distances; a batch's poses equal the single ones)."""

import json

import numpy as np
import pytest

from bench import oip_batch, prior_refinement
from service.settings import DEFAULT_BUNDLE_DIR


def test_prior_refinement_on_the_bundle_samples(tmp_path, capsys):
    out = tmp_path / "prior.json"
    assert prior_refinement.main(["--bundle", str(DEFAULT_BUNDLE_DIR), "--out", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert figures["frame_count"] == 7 and "sample images" in figures["frames"]
    rows = figures["prior"]
    assert [(r["distance_m"], r["angle_deg"]) for r in rows] == [
        (d, a) for d in prior_refinement.DISTANCES_M for a in prior_refinement.ANGLES_DEG]
    for row in rows:
        assert row["start"]["position_m"] == pytest.approx(row["distance_m"])
        assert row["start"]["orientation_deg"] == pytest.approx(row["angle_deg"], abs=1e-4)
        assert set(row) == {"distance_m", "angle_deg", "start", "refined_1", "refined_3", "matched"}
        # The default bundle has reference views: from priors this close, PnP is taken for most samples
        # and lands far closer than the prior.
        assert row["matched"]["accepted_fraction"] >= 0.5
        assert row["matched"]["position_m"] < 0.5 * row["distance_m"]
    confidence = figures["confidence"]
    split = confidence["by_converged"]
    assert split["converged"]["frames"] + split["not_converged"]["frames"] == 7
    assert all(v is None or -1 <= v <= 1 for v in confidence["rank_correlation"].values())
    # The default bundle's steps keep the position (translation gain 0): every last step moves 0 m, no
    # ranking exists, and the file says null (standard JSON), not NaN.
    assert confidence["rank_correlation"]["last_step_m_vs_position_error"] is None and "NaN" not in out.read_text()
    assert "prior 0.5 m / 20.0 deg" in capsys.readouterr().out


def test_prior_refinement_on_a_dataset_split(pipeline_bundle, pipeline_dataset, tmp_path):
    out = tmp_path / "prior.json"
    prior_refinement.main(["--bundle", str(pipeline_bundle), "--data", str(pipeline_dataset),
                           "--frames-per-scene", "2", "--out", str(out)])
    figures = json.loads(out.read_text())
    assert "test split" in figures["frames"] and figures["frame_count"] >= 2


def test_oip_batch_poses_equal_single_ones(pipeline_bundle, tmp_path, capsys):
    out = tmp_path / "oip.json"
    oip_batch.main(["--bundle", str(pipeline_bundle), "--batches", "1", "3", "--rounds", "1", "--requests", "1",
                    "--out", str(out)])
    figures = json.loads(out.read_text())["batches"]
    assert set(figures) == {"1", "3"} and figures["3"]["requests"] == 1
    for row in figures.values():
        assert row["images_per_s"] > 0
        assert row["deviation_from_alone"]["max_position_m"] < 1e-4  # a float32 bundle: batching changes nothing
    assert "B=3:" in capsys.readouterr().out
