"""bench.bundle_accuracy on the smoke pipeline bundle: figures per method that match the ground
truth, and `--record` writing a bundle's own figures into its manifest."""

import json
import math
import shutil

import numpy as np
import pytest

pytest.importorskip("torch")

from bench.bundle_accuracy import evaluate_bundle, main, record_metrics  # noqa: E402
from larpose.bundle import load_manifest  # noqa: E402
from larpose.data.index import load_split  # noqa: E402
from larpose.matching import KeyframeConfig, add_reference_views  # noqa: E402
from larpose.metrics import pose_errors  # noqa: E402


@pytest.fixture()
def bundle_copy(pipeline_bundle, tmp_path):
    return shutil.copytree(pipeline_bundle, tmp_path / "bundle")


def test_figures_are_the_errors_of_its_estimates(pipeline_bundle, pipeline_dataset):
    figures = evaluate_bundle(pipeline_bundle, pipeline_dataset, iterations=2)
    labels = load_split(pipeline_dataset, "test")
    assert figures["frames"] == len(labels)
    assert set(figures["methods"]) == {"apr", "refined_1", "refined_2"}
    for name, summary in figures["methods"].items():
        pose = figures["estimates"][name]
        pos, rot = pose_errors(pose[:, :3], pose[:, 3:], labels.t, labels.q)
        medians = [s["median_position_m"] for s in summary["scenes"].values()]
        assert math.isclose(summary["mean_of_medians"]["position_m"], float(np.mean(medians)))
        assert min(medians) >= float(pos.min()) - 1e-9 and max(medians) <= float(pos.max()) + 1e-9
        assert np.all(np.isfinite(rot))
    assert figures["estimates"]["refined_2"].shape == (len(labels), 7)


def test_record_writes_the_bundles_own_figures(bundle_copy, pipeline_dataset):
    before = load_manifest(bundle_copy)
    figures = evaluate_bundle(bundle_copy, pipeline_dataset, iterations=1)
    record_metrics(bundle_copy, figures)
    after = load_manifest(bundle_copy, verify=True)
    assert after.bundle_id == before.bundle_id and after.graphs == before.graphs
    assert after.metrics["methods"] == json.loads(json.dumps(figures["methods"]))
    assert after.metrics["iterations"] == 1 and after.metrics["frames"] == figures["frames"]
    assert "float32" in after.metrics["source"]
    assert before.metrics is None or before.metrics["source"] != after.metrics["source"]


def test_record_keeps_the_baselines_of_the_same_split_only_when_asked(bundle_copy, pipeline_dataset):
    first = evaluate_bundle(bundle_copy, pipeline_dataset, iterations=0)
    chance = json.loads(json.dumps(first["methods"]["apr"])) | {"note": "a baseline row"}
    record_metrics(bundle_copy, first | {"methods": first["methods"] | {"chance": chance}})
    again = evaluate_bundle(bundle_copy, pipeline_dataset, iterations=1)
    record_metrics(bundle_copy, again, keep_baselines=True)
    kept = load_manifest(bundle_copy).metrics
    assert kept["methods"]["chance"] == chance and kept["carried_over"] == ["chance"]
    assert kept["methods"]["refined_1"] == json.loads(json.dumps(again["methods"]["refined_1"]))
    record_metrics(bundle_copy, again)
    assert "chance" not in load_manifest(bundle_copy).metrics["methods"]
    other_split = evaluate_bundle(bundle_copy, pipeline_dataset, split="train", iterations=0)
    with pytest.raises(ValueError, match="no baselines to keep"):
        record_metrics(bundle_copy, other_split, keep_baselines=True)


def test_record_refuses_another_bundles_figures(bundle_copy, pipeline_dataset, tmp_path):
    figures = evaluate_bundle(bundle_copy, pipeline_dataset, iterations=0)
    figures["bundle"]["bundle_id"] = "larpose-000000000000"
    with pytest.raises(ValueError, match="cannot be recorded"):
        record_metrics(bundle_copy, figures)


def test_cli_records_and_writes_json(bundle_copy, pipeline_dataset, tmp_path, capsys):
    out = tmp_path / "accuracy.json"
    assert main([str(bundle_copy), "--data", str(pipeline_dataset), "--iterations", "1", "--out", str(out),
                 "--record"]) == 0
    result = json.loads(out.read_text())
    assert result["bundle"]["methods"] == load_manifest(bundle_copy).metrics["methods"]
    assert "recorded in" in capsys.readouterr().out


def test_matched_counts_the_pnp_poses_taken_and_those_off(bundle_copy, pipeline_dataset):
    add_reference_views(bundle_copy, pipeline_dataset, KeyframeConfig(spacing_m=0.0, spacing_deg=0.0, features=300))
    # The smoke APR is near its training frames (within the 1 m gate), far from the test walk's.
    figures = evaluate_bundle(bundle_copy, pipeline_dataset, split="train", iterations=1)
    labels = load_split(pipeline_dataset, "train")
    matched, estimates = figures["methods"]["matched"], figures["estimates"]
    taken = estimates["match_accepted"]
    assert matched["accepted_fraction"] == pytest.approx(taken.mean()) and taken.any()
    # Frames not taken answer the refined pose; those taken answer PnP's, off or not by 25 cm / 10 deg.
    np.testing.assert_array_equal(estimates["matched"][~taken], estimates["refined_1"][~taken])
    pos, rot = pose_errors(estimates["matched"][:, :3], estimates["matched"][:, 3:], labels.t, labels.q)
    assert matched["accepted_off_fraction"] == pytest.approx(((pos > 0.25) | (rot > 10))[taken].mean())
