"""`larpose eval`: the nearest-training-pose retrieval, the per-frame CSV and the summary JSON."""

import csv
import json
import math
import shutil

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from larpose.cli import main as cli_main  # noqa: E402
from larpose.data.labels_csv import LabelTable  # noqa: E402
from larpose.data.scene_list import SceneList  # noqa: E402
from larpose.errors import CheckpointError  # noqa: E402
from larpose.metrics import summarize_by_scene  # noqa: E402
from larpose.pose import orientation_error_deg, position_error_m  # noqa: E402
from training import evaluate_run  # noqa: E402
from training.checkpoint import load_checkpoint, load_model  # noqa: E402
from training.datasets import FrameImages, Split, load_dataset  # noqa: E402
from training.apr_cache import apr_latents, cached_apr_latents  # noqa: E402
from training.evaluate import (  # noqa: E402
    NEAREST_ROW,
    localize_frames,
    query_latents,
    retrieve_nearest,
    score,
    uses_cached_apr,
)
from training.profiles import SMOKE  # noqa: E402

SCENES = SceneList(("a", "b"))


def _quat_z(deg: float) -> list[float]:
    half = math.radians(deg) / 2
    return [math.cos(half), 0.0, 0.0, math.sin(half)]


def _split(scenes, t, q) -> Split:
    n = len(scenes)
    labels = LabelTable(scene=np.array(scenes), split=np.array(["train"] * n), seq=np.array(["seq-01"] * n),
                        img_path=np.array([f"{s}/seq-01/frame-{i:06d}.color.png" for i, s in enumerate(scenes)]),
                        t=np.array(t, dtype=np.float64), q=np.array(q, dtype=np.float64))
    return Split.of(labels, SCENES)


def test_nearest_pose_uses_normalised_distances_within_the_estimated_scene():
    # Scene a, seen from an estimate at the origin with identity rotation:
    #   row 0: |dt| = 1.0, |dq| = 0                      -> 1.0/2 + 0             = 0.5
    #   row 1: |dt| = 0.1, |dq| = 2 sin(12.5°) = 0.4329  -> 0.1/2 + 0.4329/0.7654 = 0.616
    #   row 2: |dt| = 2.0, |dq| = 2 sin(22.5°) = 0.7654 -> 1 + 1                 = 2.0
    # so row 0 wins, although row 1 has the smaller raw sum (0.533 < 1.0). Row 3 (scene b) is an
    # exact match but belongs to another scene.
    database = _split(["a", "a", "a", "b"], [[1, 0, 0], [0.1, 0, 0], [2, 0, 0], [0, 0, 0]],
                      [_quat_z(0), _quat_z(50), _quat_z(90), _quat_z(0)])
    estimates = np.array([[0, 0, 0] + _quat_z(0), [0.1, 0, 0] + _quat_z(50), [0, 0, 0] + _quat_z(0)])
    rows = retrieve_nearest(estimates, np.array([0, 0, 1]), database)
    assert rows.tolist() == [0, 1, 3]


def test_nearest_variant_refines_from_the_retrieved_training_pose(smoke_run, tiny_dataset):
    apr, rpr = load_model(smoke_run / "apr.pt", "apr"), load_model(smoke_run / "rpr.pt", "pae_rpr")
    _, train, test = load_dataset(tiny_dataset)
    images = FrameImages(tiny_dataset, test.labels, SMOKE.image)  # smoke_run is trained with SMOKE
    rows = np.arange(len(test))
    out = localize_frames(apr, rpr, images, rows, 2, 16, nearest_db=train)
    assert list(out) == ["apr", "refined_1", "refined_2", "nearest", "nearest_refined_1", "nearest_refined_2",
                         NEAREST_ROW, "scene"]
    np.testing.assert_array_equal(out[NEAREST_ROW], retrieve_nearest(out["apr"], out["scene"], train))
    np.testing.assert_allclose(out["nearest"], train.poses[out[NEAREST_ROW]], atol=1e-6)
    with torch.no_grad():
        img = images.test_batch(rows)
        scene = torch.from_numpy(out["scene"])
        latents = query_latents(apr.eval(), rpr.eval(), img, scene)
        start = torch.from_numpy(train.poses[out[NEAREST_ROW]])
        z_x, z_q, memory = latents
        first = rpr.refine_step(z_x, z_q, start, scene, memory)
        second = rpr.refine_step(z_x, z_q, first, scene, memory)
    np.testing.assert_allclose(out["nearest_refined_1"], first.double().numpy(), atol=1e-5)
    np.testing.assert_allclose(out["nearest_refined_2"], second.double().numpy(), atol=1e-5)
    assert not np.allclose(out["nearest_refined_1"], out["refined_1"], atol=1e-4)


def test_cached_apr_outputs_give_the_same_estimates_without_images(smoke_run, tiny_dataset):
    apr, rpr = load_model(smoke_run / "apr.pt", "apr"), load_model(smoke_run / "rpr.pt", "pae_rpr")
    assert rpr.config.visual_encoder == "shared"
    _, train, test = load_dataset(tiny_dataset)
    images = FrameImages(tiny_dataset, test.labels, SMOKE.image)
    rows = np.arange(len(test))
    computed = localize_frames(apr, rpr, images, rows, 2, 16, nearest_db=train)
    cache = apr_latents(smoke_run, "test", apr, tiny_dataset, test, SMOKE)
    assert uses_cached_apr(rpr, cache) and uses_cached_apr(None, cache) and not uses_cached_apr(rpr, None)

    class NoImages(FrameImages):
        def test_batch(self, rows):
            raise AssertionError("an image was read although the APR outputs are cached")

    cached = localize_frames(apr, rpr, NoImages(tiny_dataset, test.labels, SMOKE.image), rows, 2, 16,
                             nearest_db=train, apr_outputs=cache)
    assert list(cached) == list(computed)
    for name in computed:
        np.testing.assert_allclose(cached[name], computed[name], atol=1e-5, err_msg=name)
    # A cache of another APR would give other numbers: it is keyed by apr.pt's sha256.
    other = tiny_dataset.parent / "other-run"
    shutil.copytree(smoke_run, other, dirs_exist_ok=True)
    torch.save({"changed": torch.zeros(1)}, other / "apr.pt")
    assert cached_apr_latents(other, "test", test, SMOKE.image) is None
    assert cached_apr_latents(smoke_run, "test", test, SMOKE.image) is not None


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_eval_command_writes_frames_csv_and_summary(smoke_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run, ignore=shutil.ignore_patterns("cache", "pairs"))
    assert cli_main(["eval", str(run), "--data", str(tiny_dataset), "--iterations", "3", "--threads", "1"]) == 0
    summary = json.loads((run / "eval" / "test_summary.json").read_text())
    assert summary["apr_outputs"] == "computed"  # no cache/ was copied
    methods = ["apr", "refined_1", "refined_2", "refined_3", "nearest", "nearest_refined_1", "nearest_refined_2",
               "nearest_refined_3", "chance", "retrieval_top1", "retrieval_topk", "oracle"]
    assert list(summary["methods"]) == methods and summary["iterations"] == 3
    assert summary["ratio_to_chance"]["chance"] == {"position": 1.0, "orientation": 1.0}
    assert summary["ratio_to_chance"]["apr"]["position"] == pytest.approx(
        summary["headline"]["apr"]["position_m"] / summary["headline"]["chance"]["position_m"])
    _, train, test = load_dataset(tiny_dataset)
    assert summary["frames"] == len(test) and summary["nearest_database"]["frames"] == len(train)
    assert set(summary["checkpoints"]) == {"apr.pt", "pae.pt", "rpr.pt"}

    rows = _read_csv(run / "eval" / "test_frames.csv")
    assert [r["image"] for r in rows] == test.labels.img_path.tolist()
    assert [r["scene"] for r in rows] == test.labels.scene.tolist()
    gt_t = np.array([[float(r[f"gt_t{i}"]) for i in (1, 2, 3)] for r in rows])
    np.testing.assert_array_equal(gt_t, test.labels.t)  # repr floats round-trip exactly
    assert set(r["nearest_image"] for r in rows) <= set(train.labels.img_path.tolist())
    for method in methods:
        t = np.array([[float(r[f"{method}_t{i}"]) for i in (1, 2, 3)] for r in rows])
        q = np.array([[float(r[f"{method}_q{i}"]) for i in (1, 2, 3, 4)] for r in rows])
        pos = np.array([float(r[f"{method}_position_error_m"]) for r in rows])
        rot = np.array([float(r[f"{method}_orientation_error_deg"]) for r in rows])
        np.testing.assert_allclose(pos, position_error_m(t, test.labels.t), atol=1e-12)
        np.testing.assert_allclose(rot, orientation_error_deg(q, test.labels.q), atol=1e-9)
        expected = summarize_by_scene(test.labels.scene, pos, rot, scene_order=("aisle", "shelf"))
        assert summary["methods"][method]["mean_of_medians"] == pytest.approx(expected["mean_of_medians"])
        assert summary["methods"][method]["all"]["recall"] == pytest.approx(expected["all"]["recall"])

    # The same pipeline scored the run at the end of training: the numbers must agree.
    trained = json.loads((run / "rpr_metrics.json").read_text())["test"]
    for method in ("apr", "refined_1", "refined_2", "refined_3"):
        assert summary["methods"][method]["mean_of_medians"] == pytest.approx(trained[method]["mean_of_medians"])


def test_failed_estimates_are_infinite_errors_in_the_csv_and_the_summary():
    frames = _split(["a", "a", "b", "b"], [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [_quat_z(0)] * 4)
    apr = frames.poses.astype(np.float64).copy()
    apr[:, 0] += 0.02  # 2 cm off, exact rotation
    apr[1, :] = np.nan  # a failure in scene a
    estimates = {"apr": apr, "scene": np.array([0, 0, 1, 1])}
    header, rows = evaluate_run.frames_table(estimates, frames, SCENES)
    column = header.index("apr_position_error_m")
    assert [row[column] for row in rows] == [repr(0.02), "inf", repr(0.02), repr(0.02)]
    assert rows[1][header.index("apr_orientation_error_deg")] == "inf"
    summary = score(estimates, frames, SCENES)["apr"]
    assert summary["all"]["frames"] == 4 and summary["all"]["recall"]["5cm_5deg"] == 0.75
    assert summary["scenes"]["a"]["median_position_m"] == math.inf  # median of (0.02, inf)
    assert summary["scenes"]["b"]["median_position_m"] == pytest.approx(0.02)


def test_eval_with_translation_gain_zero_refines_the_orientation_alone(smoke_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run, ignore=shutil.ignore_patterns("cache", "pairs"))
    assert cli_main(["eval", str(run), "--data", str(tiny_dataset), "--iterations", "2", "--threads", "1",
                     "--translation-gain", "0", "--out", str(tmp_path / "kept")]) == 0
    summary = json.loads((tmp_path / "kept" / "test_summary.json").read_text())
    assert summary["translation_gain"] == 0.0
    rows = _read_csv(tmp_path / "kept" / "test_frames.csv")
    column = lambda method, part, n: np.array([[float(r[f"{method}_{part}{i}"]) for i in range(1, n + 1)] for r in rows])
    for method in ("refined_2", "nearest_refined_2"):
        start = "apr" if method == "refined_2" else "nearest"
        np.testing.assert_allclose(column(method, "t", 3), column(start, "t", 3), atol=1e-6)
        assert np.abs(column(method, "q", 4) - column(start, "q", 4)).max() > 1e-4  # the orientation moves


def test_eval_refuses_an_rpr_trained_on_other_checkpoints(smoke_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run, ignore=shutil.ignore_patterns("cache", "pairs"))
    ckpt = load_checkpoint(run / "pae.pt", "pae")
    ckpt["step"] += 1
    torch.save(ckpt, run / "pae.pt")
    with pytest.raises(CheckpointError, match="rpr.pt: was trained from other apr.pt/pae.pt"):
        evaluate_run.main(run, tiny_dataset, iterations=1, threads=1)


def test_eval_of_the_apr_alone_needs_no_rpr(smoke_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(smoke_run / "apr.pt", run / "apr.pt")
    with pytest.raises(CheckpointError, match="rpr.pt: missing"):
        evaluate_run.main(run, tiny_dataset, iterations=2, threads=1)
    summary = json.loads(evaluate_run.main(run, tiny_dataset, iterations=0, out=tmp_path / "out",
                                           threads=1).read_text())
    assert list(summary["methods"]) == ["apr", "chance", "retrieval_top1", "retrieval_topk", "oracle"]
    apr = json.loads((smoke_run / "apr_metrics.json").read_text())["test"]["apr"]
    assert summary["methods"]["apr"]["mean_of_medians"] == pytest.approx(apr["mean_of_medians"])
    assert (tmp_path / "out" / "test_frames.csv").is_file()


def test_held_out_frames_are_scored_into_their_own_folder(smoke_run, tiny_dataset, tmp_path):
    """--frames-from DIR writes RUN_DIR/eval-<DIR's name>/, so the split's own figures stay."""
    from tests.training.conftest import build_dataset

    held_out = build_dataset(tmp_path / "held-out", seed=9)
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(smoke_run / "apr.pt", run / "apr.pt")
    own = json.loads(evaluate_run.main(run, tiny_dataset, iterations=0, threads=1).read_text())
    path = evaluate_run.main(run, tiny_dataset, iterations=0, threads=1, frames_from=held_out)
    assert path == run / "eval-held-out" / "test_summary.json"
    other = json.loads(path.read_text())
    assert other["frames_dir"] == str(held_out) and own["frames_dir"] == str(tiny_dataset)
    assert json.loads((run / "eval" / "test_summary.json").read_text()) == own
    assert other["methods"]["apr"]["mean_of_medians"] != own["methods"]["apr"]["mean_of_medians"]
