"""The smoke profile end to end on the tiny dataset: every stage trains, lowers its loss, writes
loadable checkpoints and metrics, and is skipped or resumed as documented."""

import dataclasses
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from larpose.cli import build_parser  # noqa: E402
from larpose.cli import main as cli_main  # noqa: E402
from larpose.errors import CheckpointError, DatasetFormatError, MissingExtraError  # noqa: E402
from models.pose_autoencoder import PoseAutoEncoder  # noqa: E402
from training import train_apr, train_pae  # noqa: E402
from larpose.provenance import dataset_labels_hash  # noqa: E402
from training.checkpoint import REQUIRED_KEYS, load_checkpoint, load_model  # noqa: E402
from training.datasets import load_dataset  # noqa: E402
from training.evaluate import evaluate_pae  # noqa: E402
from training.loop import autocast_dtype  # noqa: E402
from training.profiles import SMOKE  # noqa: E402
from training.apr_cache import apr_latents  # noqa: E402
from tests.training.conftest import build_dataset  # noqa: E402

STAGE_KINDS = {"apr": "apr", "pae": "pae", "rpr": "pae_rpr", "image_rpr": "image_rpr",
               "concat_pae_rpr": "concat_pae_rpr"}


@pytest.mark.parametrize("name", list(STAGE_KINDS))
def test_every_stage_lowers_its_loss_and_writes_a_contract_checkpoint(smoke_run, tiny_dataset, name):
    ckpt = load_checkpoint(smoke_run / f"{name}.pt", STAGE_KINDS[name])
    assert set(REQUIRED_KEYS) <= set(ckpt)
    history = ckpt["metrics"]["train_history"]
    assert len(history) >= 2 and history[-1]["loss"] < history[0]["loss"]
    assert ckpt["scenes"] == ["aisle", "shelf"]
    assert ckpt["dataset"]["hash"] == dataset_labels_hash(tiny_dataset)
    assert ckpt["epoch"] == len(history) and ckpt["step"] == sum(h["steps"] for h in history)
    assert ckpt["train_config"]["profile"] == "smoke" and ckpt["versions"]["torch"] == str(torch.__version__)
    assert not (smoke_run / f"{name}_last.pt").exists()
    on_disk = json.loads((smoke_run / f"{name}_metrics.json").read_text())
    assert on_disk["test"].keys() == ckpt["metrics"]["test"].keys()
    for summary in on_disk["test"].values():
        assert set(summary["scenes"]) == {"aisle", "shelf"}
        assert all(np.isfinite(s["median_position_m"]) for s in summary["scenes"].values())


def test_rpr_metrics_compare_the_apr_with_one_to_three_refinements(smoke_run):
    metrics = json.loads((smoke_run / "rpr_metrics.json").read_text())
    assert list(metrics["test"]) == ["apr", "refined_1", "refined_2", "refined_3"]
    apr = json.loads((smoke_run / "apr_metrics.json").read_text())["test"]["apr"]
    assert metrics["test"]["apr"]["mean_of_medians"] == pytest.approx(apr["mean_of_medians"])
    assert metrics["pairs"]["camnet"] > 0 and metrics["pairs"]["perturbed_per_epoch"] == metrics["pairs"]["camnet"]
    baselines = json.loads((smoke_run / "baselines_metrics.json").read_text())
    assert list(baselines["test"]) == ["apr", "image_rpr", "concat_pae_rpr"]


def test_pae_fit_brings_its_latents_close_to_the_aprs(smoke_run, tiny_dataset):
    history = load_checkpoint(smoke_run / "pae.pt", "pae")["metrics"]["train_history"]
    assert history[-1]["latent_mse"] < history[0]["latent_mse"] / 3
    scene_list, train, _ = load_dataset(tiny_dataset)
    apr = load_model(smoke_run / "apr.pt", "apr")
    latents = apr_latents(smoke_run, "train", apr, tiny_dataset, train, SMOKE)
    trained = load_model(smoke_run / "pae.pt", "pae")
    torch.manual_seed(SMOKE.seed)
    untrained = PoseAutoEncoder(trained.config)
    mse_trained = evaluate_pae(apr, trained, latents, train, scene_list)["pae_from_ground_truth"]["latent_mse"]
    mse_untrained = evaluate_pae(apr, untrained, latents, train, scene_list)["pae_from_ground_truth"]["latent_mse"]
    assert mse_trained < mse_untrained / 5
    # The APR estimate goes in as the refiner reads it, its quaternion normalised: scaling the raw
    # quaternion changes nothing.
    scaled = dict(latents, pose_pred=np.concatenate([latents["pose_pred"][:, :3], 3 * latents["pose_pred"][:, 3:]], 1))
    reading, of_scaled = (evaluate_pae(apr, trained, x, train, scene_list)["pae_from_apr_estimate"]
                          for x in (latents, scaled))
    assert of_scaled["mean_of_medians"] == pytest.approx(reading["mean_of_medians"], rel=1e-5)
    assert of_scaled["latent_mse"] == pytest.approx(reading["latent_mse"], rel=1e-5)


def test_frozen_parts_are_cached_and_not_changed(smoke_run):
    assert (smoke_run / "cache" / "apr_latents_train.pt").is_file()
    assert (smoke_run / "cache" / "apr_latents_test.pt").is_file()
    assert len(list((smoke_run / "pairs").glob("camnet_pairs_*.csv"))) == 1
    rpr = load_model(smoke_run / "rpr.pt", "pae_rpr")
    pae = load_model(smoke_run / "pae.pt", "pae")
    for a, b in zip(rpr.pae.state_dict().values(), pae.state_dict().values()):  # smoke: finetune_pae=False
        assert torch.equal(a, b)


def test_finished_stage_is_skipped(smoke_run, tiny_dataset):
    before = (smoke_run / "apr.pt").stat().st_mtime_ns
    assert train_apr.main(SMOKE, tiny_dataset, smoke_run) == smoke_run / "apr.pt"
    assert (smoke_run / "apr.pt").stat().st_mtime_ns == before


def test_cli_all_skips_finished_stages(smoke_run, tiny_dataset, capsys):
    mtimes = {n: (smoke_run / f"{n}.pt").stat().st_mtime_ns for n in ("apr", "pae", "rpr")}
    assert cli_main(["train", "all", "--data", str(tiny_dataset), "--profile", "smoke", "--out", str(smoke_run)]) == 0
    assert capsys.readouterr().out.split() == [str(smoke_run / f"{n}.pt") for n in ("apr", "pae", "rpr")]
    assert mtimes == {n: (smoke_run / f"{n}.pt").stat().st_mtime_ns for n in ("apr", "pae", "rpr")}


def test_stage_resumes_from_its_last_epoch(smoke_run, tiny_dataset, tmp_path):
    """A PAE interrupted after epoch 2 of 4 resumes at epoch 3 with the same first epochs."""
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(smoke_run / "apr.pt", run / "apr.pt")
    shutil.copytree(smoke_run / "cache", run / "cache")
    def with_epochs(n):
        return dataclasses.replace(SMOKE, pae=dataclasses.replace(SMOKE.pae, optim=dataclasses.replace(
            SMOKE.pae.optim, epochs=n)))

    short = with_epochs(2)
    first = load_checkpoint(train_pae.main(short, tiny_dataset, run), "pae")
    (run / "pae.pt").rename(run / "pae_last.pt")  # as if the 4-epoch run had stopped after epoch 2
    resumed = load_checkpoint(train_pae.main(with_epochs(4), tiny_dataset, run), "pae")
    assert resumed["epoch"] == 4 and [h["epoch"] for h in resumed["metrics"]["train_history"]] == [1, 2, 3, 4]
    assert resumed["metrics"]["train_history"][:2] == first["metrics"]["train_history"]
    assert resumed["step"] == 2 * first["step"]


def test_rejects_a_pae_whose_apr_was_retrained(smoke_run, tiny_dataset, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(smoke_run, run, ignore=shutil.ignore_patterns("cache", "pairs"))
    ckpt = load_checkpoint(run / "apr.pt", "apr")
    ckpt["step"] += 1
    torch.save(ckpt, run / "apr.pt")
    with pytest.raises(CheckpointError, match="pae.pt: was trained from other apr"):
        train_pae.main(SMOKE, tiny_dataset, run)


def test_cli_names_the_missing_extra(monkeypatch, tmp_path):
    """Without torch (simulated: find_spec reports it absent) the handler names the extra to install."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    args = build_parser().parse_args(["train", "apr", "--data", str(tmp_path), "--out", str(tmp_path)])
    with pytest.raises(MissingExtraError, match=r"larpose\[train\]"):
        args.handler(args)


def test_cli_module_does_not_import_torch():
    code = "import sys, larpose.cli, training.cli; larpose.cli.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _variant(**stages):
    """SMOKE with stage fields replaced: _variant(rpr={"pairs": "perturbed"}, ...)."""
    replaced = {name: dataclasses.replace(getattr(SMOKE, name), **fields) for name, fields in stages.items()}
    return dataclasses.replace(SMOKE, **replaced)


def _run_with_parents(smoke_run, tmp_path, *names):
    run = tmp_path / "run"
    run.mkdir()
    for name in names:
        shutil.copy(smoke_run / f"{name}.pt", run / f"{name}.pt")
    shutil.copytree(smoke_run / "cache", run / "cache")
    return run


def test_pae_reading_of_the_reference_code_trains_on_apr_estimates(smoke_run, tiny_dataset, tmp_path):
    run = _run_with_parents(smoke_run, tmp_path, "apr")
    profile = _variant(pae={"pae_input": "apr_estimate", "pae_pose_loss_weight": 0.0})
    ckpt = load_checkpoint(train_pae.main(profile, tiny_dataset, run), "pae")
    history = ckpt["metrics"]["train_history"]
    assert history[-1]["latent_mse"] < history[0]["latent_mse"] / 3
    assert ckpt["train_config"]["stage"]["pae_input"] == "apr_estimate"


def test_pae_trained_on_apr_estimates_reads_their_quaternion_normalised(smoke_run, tiny_dataset, tmp_path,
                                                                        monkeypatch):
    """The raw estimate's quaternion norm is whatever the APR heads learnt; the PAE trains on the unit
    quaternion, as evaluate_pae and the refiner read it, so scaling the raw one trains the same PAE."""
    profile = _variant(pae={"pae_input": "apr_estimate"})
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    first = load_checkpoint(train_pae.main(profile, tiny_dataset, _run_with_parents(smoke_run, tmp_path / "a", "apr")),
                            "pae")
    original = train_pae.apr_latents

    def scaled(*args, **kwargs):
        latents = original(*args, **kwargs)
        pose = latents["pose_pred"].copy()
        pose[:, 3:] *= -25.0
        return dict(latents, pose_pred=pose)

    monkeypatch.setattr(train_pae, "apr_latents", scaled)
    second = load_checkpoint(train_pae.main(profile, tiny_dataset, _run_with_parents(smoke_run, tmp_path / "b", "apr")),
                             "pae")
    for a, b in zip(first["metrics"]["train_history"], second["metrics"]["train_history"]):
        assert b["latent_mse"] == pytest.approx(a["latent_mse"], rel=1e-4)


def test_apr_trains_under_bfloat16_autocast_into_float32_weights(smoke_run, tiny_dataset, tmp_path):
    """``precision="bfloat16"``: the same seed and batches as the float32 smoke APR, but the forward's products
    in bfloat16, so the weights come out float32, near the float32 run's and not equal to them."""
    run = _run_with_parents(smoke_run, tmp_path)
    ckpt = load_checkpoint(train_apr.main(_variant(apr={"precision": "bfloat16"}), tiny_dataset, run), "apr")
    history = ckpt["metrics"]["train_history"]
    assert history[-1]["loss"] < history[0]["loss"] and ckpt["train_config"]["stage"]["precision"] == "bfloat16"
    reference = load_checkpoint(smoke_run / "apr.pt", "apr")["state_dict"]
    trained = [k for k, v in ckpt["state_dict"].items() if v.is_floating_point() and not torch.equal(v, reference[k])]
    assert trained and all(ckpt["state_dict"][k].dtype == torch.float32 for k in trained)
    first = reference[trained[0]]
    assert (ckpt["state_dict"][trained[0]] - first).abs().max() < 0.1 * first.abs().max() + 1e-3


@pytest.mark.parametrize("native", [False, True])
def test_auto_precision_is_bfloat16_only_where_the_cpu_computes_it(monkeypatch, native):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert autocast_dtype("auto") == (torch.bfloat16 if native else torch.float32)
    assert autocast_dtype("bfloat16") == torch.bfloat16 and autocast_dtype("float32") == torch.float32


def test_auto_precision_without_native_bfloat16_trains_the_float32_apr(smoke_run, tiny_dataset, tmp_path, monkeypatch):
    """The same weights to the bit as the float32 smoke APR, and the checkpoint says which dtype it trained in."""
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    run = _run_with_parents(smoke_run, tmp_path)
    ckpt = load_checkpoint(train_apr.main(_variant(apr={"precision": "auto"}), tiny_dataset, run), "apr")
    reference = load_checkpoint(smoke_run / "apr.pt", "apr")
    assert ckpt["train_config"]["stage"]["precision"] == "auto"
    assert ckpt["metrics"]["forward_dtype"] == reference["metrics"]["forward_dtype"] == "float32"
    assert all(torch.equal(v, reference["state_dict"][k]) for k, v in ckpt["state_dict"].items())


def test_rpr_paper_mode_fine_tunes_its_own_visual_encoder_on_perturbed_pairs(smoke_run, tiny_dataset, tmp_path):
    from training import train_rpr

    run = _run_with_parents(smoke_run, tmp_path, "apr", "pae")
    rpr_model = dataclasses.replace(SMOKE.rpr.model, visual_encoder="paper")
    optim = dataclasses.replace(SMOKE.rpr.optim, epochs=2, max_steps_per_epoch=2, batch_size=4)
    profile = _variant(rpr={"model": rpr_model, "optim": optim, "pairs": "perturbed", "finetune_pae": True,
                            "eval_iterations": 1})
    path = train_rpr.main(profile, tiny_dataset, run)
    ckpt = load_checkpoint(path, "pae_rpr")
    assert ckpt["components"]["visual_encoder"]["num_scenes"] == 2 and ckpt["pairs_file"] is None
    assert list(ckpt["metrics"]["test"]) == ["apr", "refined_1"] and ckpt["metrics"]["pairs"]["camnet"] == 0
    rpr = load_model(path, "pae_rpr")
    apr = load_model(run / "apr.pt", "apr")
    changed = [not torch.equal(a, b) for a, b in zip(rpr.visual_encoder.state_dict().values(),
                                                     apr.state_dict().values())]
    assert any(changed)  # the copy was fine-tuned; the APR itself is untouched
    assert not any(torch.equal(a, b) for a, b in zip(rpr.pae.state_dict().values(),
                                                     load_model(run / "pae.pt", "pae").state_dict().values()))


def test_pae_stage_caches_the_image_tokens_a_tokens_rpr_reads(smoke_run, tiny_dataset, tmp_path, monkeypatch):
    from training import apr_cache, train_rpr

    run = _run_with_parents(smoke_run, tmp_path, "apr")
    (run / "cache" / "apr_latents_train.pt").unlink(missing_ok=True)
    rpr_model = dataclasses.replace(SMOKE.rpr.model, visual_encoder="tokens")
    optim = dataclasses.replace(SMOKE.rpr.optim, epochs=1, max_steps_per_epoch=2)
    profile = _variant(rpr={"model": rpr_model, "optim": optim, "eval_iterations": 1})
    train_pae.main(profile, tiny_dataset, run)
    _, train, _ = load_dataset(tiny_dataset)
    assert apr_cache.cached_apr_latents(run, "train", train, SMOKE.image, with_memory=True) is not None
    computed = []
    shared = apr_cache.shared_apr_latents
    monkeypatch.setattr(apr_cache, "shared_apr_latents",
                        lambda run_dir, split_name, *a, **k: computed.append(split_name) or shared(run_dir, split_name, *a, **k))
    ckpt = load_checkpoint(train_rpr.main(profile, tiny_dataset, run), "pae_rpr")
    assert "train" not in computed  # the RPR stage read the PAE stage's pass over the training frames
    assert ckpt["model_config"]["visual_encoder"] == "tokens"


def test_cli_refuses_to_keep_a_stage_trained_with_other_settings(smoke_run, tiny_dataset, capsys):
    args = ["train", "apr", "--data", str(tiny_dataset), "--profile", "smoke", "--out", str(smoke_run)]
    assert cli_main(args + ["--subset", "0.5"]) == 1
    assert "apr.pt: was trained with another configuration" in capsys.readouterr().err
    assert cli_main(args + ["--seed", "4"]) == 1
    assert cli_main(["train", "apr", "--data", str(tiny_dataset), "--profile", "cpu", "--out", str(smoke_run)]) == 1
    assert cli_main(args) == 0


def _with_val_split(tiny_dataset, root):
    """A copy of the tiny dataset whose test walk is also rendered as a validation walk (seq-04)."""
    from larpose.data.index import main as index
    from larpose.data.sevenscenes import write_split_file

    shutil.copytree(tiny_dataset, root)
    for scene in ("aisle", "shelf"):
        shutil.copytree(root / scene / "seq-03", root / scene / "seq-04")
        write_split_file(root / scene / "ValSplit.txt", [4])
    index(root, overwrite=True)
    return root


def test_rpr_perturbations_fitted_to_the_validation_errors(tiny_dataset, tmp_path):
    from dataclasses import asdict

    from training import train_rpr
    from training.profiles import PerturbationConfig
    from training.train_rpr import perturbation_for

    data, run = _with_val_split(tiny_dataset, tmp_path / "data"), tmp_path / "run"
    for stage in (train_apr, train_pae):
        stage.main(SMOKE, data, run)
    perturbation = PerturbationConfig(source="fit_val", fit_scale=1.0)
    profile = _variant(rpr={"pairs": "perturbed", "perturbation": perturbation, "eval_iterations": 1})
    ckpt = load_checkpoint(train_rpr.main(profile, data, run), "pae_rpr")
    val = load_dataset(data, with_val=True)[2]
    apr = load_model(run / "apr.pt", "apr")
    expected = perturbation_for(perturbation, apr_latents(run, "val", apr, data, val, SMOKE), val)
    fitted_on_train = perturbation_for(dataclasses.replace(perturbation, source="fit"),
                                       apr_latents(run, "train", apr, data, load_dataset(data)[1], SMOKE),
                                       load_dataset(data)[1])
    assert ckpt["perturbation"] == asdict(expected) != asdict(fitted_on_train)


def test_rpr_fitted_to_validation_errors_needs_a_validation_split(smoke_run, tiny_dataset, tmp_path):
    from training import train_rpr
    from training.profiles import PerturbationConfig

    run = _run_with_parents(smoke_run, tmp_path, "apr", "pae")
    profile = _variant(rpr={"pairs": "perturbed", "perturbation": PerturbationConfig(source="fit_val")})
    with pytest.raises(ValueError, match="needs a validation split"):
        train_rpr.main(profile, tiny_dataset, run)


def test_cli_set_trains_a_profile_variant_and_records_it(smoke_run, tiny_dataset, tmp_path, capsys):
    """``--set`` overrides dotted profile fields (a literal, or the text itself); the residual RPR trains
    with the APR's position head copied in and frozen. An unknown field is a one-line usage error."""
    run = _run_with_parents(smoke_run, tmp_path, "apr", "pae")
    args = ["train", "rpr", "--data", str(tiny_dataset), "--profile", "smoke", "--out", str(run)]
    assert cli_main(args + ["--set", "rpr.model.translation_residual=True", "--set", "rpr.optim.epochs=2",
                            "--set", "rpr.pairs=perturbed"]) == 0
    stage = load_checkpoint(run / "rpr.pt", "pae_rpr")["train_config"]["stage"]
    assert stage["model"]["translation_residual"] is True and stage["optim"]["epochs"] == 2
    assert stage["pairs"] == "perturbed"
    rpr, apr = load_model(run / "rpr.pt", "pae_rpr"), load_model(run / "apr.pt", "apr")
    for name, value in apr.regressor_head_t.state_dict().items():
        torch.testing.assert_close(rpr.apr_head_x.state_dict()[name], value, rtol=0, atol=0)
    capsys.readouterr()
    assert cli_main(args + ["--set", "rpr.model.layers=3"]) == 1
    assert "--set rpr.model.layers=3: PAERPRConfig has no field 'layers'" in capsys.readouterr().err


def test_rpr_trains_on_frames_the_apr_never_saw(smoke_run, tiny_dataset, tmp_path, capsys):
    """``--rpr-data``: the RPR's pairs, latents and fitted perturbation come from another dataset of the
    same scenes (its own latent cache), the checkpoint records that dataset, and a checkpoint trained
    on other frames is not kept."""
    from dataclasses import asdict

    from larpose.data.scene_list import SceneList
    from training.train_rpr import perturbation_for, rpr_frames

    frames_dir = build_dataset(tmp_path / "walks", seed=5)
    run = _run_with_parents(smoke_run, tmp_path, "apr", "pae")
    args = ["train", "rpr", "--data", str(tiny_dataset), "--profile", "smoke", "--out", str(run),
            "--set", "rpr.pairs=perturbed"]
    assert cli_main(args + ["--rpr-data", str(frames_dir)]) == 0
    ckpt = load_checkpoint(run / "rpr.pt", "pae_rpr")
    assert ckpt["train_config"]["frames"]["hash"] == dataset_labels_hash(frames_dir) != dataset_labels_hash(tiny_dataset)
    assert ckpt["dataset"]["hash"] == dataset_labels_hash(tiny_dataset)

    apr = load_model(run / "apr.pt", "apr")
    frames = rpr_frames(frames_dir, SceneList.for_dataset(tiny_dataset))
    assert (run / "cache" / "apr_latents_rpr_frames.pt").is_file()
    fitted = perturbation_for(SMOKE.rpr.perturbation, apr_latents(run, "rpr_frames", apr, frames_dir, frames, SMOKE),
                              frames)
    train = load_dataset(tiny_dataset)[1]
    on_train = perturbation_for(SMOKE.rpr.perturbation, apr_latents(run, "train", apr, tiny_dataset, train, SMOKE),
                                train)
    assert ckpt["perturbation"] == asdict(fitted) != asdict(on_train)

    capsys.readouterr()
    assert cli_main(args) == 1  # the same settings on the APR's own frames: another configuration
    assert "rpr.pt: was trained with another configuration" in capsys.readouterr().err

    SceneList(("shelf", "aisle")).write(frames_dir / "scenes.json")
    with pytest.raises(DatasetFormatError, match="hold scenes"):
        rpr_frames(frames_dir, SceneList.for_dataset(tiny_dataset))


def test_unrolled_steps_train_from_the_poses_the_refinement_yields(smoke_run, tiny_dataset, tmp_path):
    """``rpr.unrolled_steps``: step k of a pair starts from the pose inference's refinement step gives
    after step k-1 (no gradient through it), its target is the relative pose from the query to that
    start (the numpy twin's), and a smoke run of 3 steps lowers the loss and records the setting."""
    from larpose.pose import join_pose, relative_pose
    from training import train_rpr

    rpr = load_model(smoke_run / "rpr.pt", "pae_rpr").eval()
    rng = np.random.default_rng(0)
    n, d = 5, rpr.config.d_model
    latents = (torch.randn(n, d), torch.randn(n, d))
    scene = torch.from_numpy(rng.integers(0, 2, n))
    q = rng.normal(size=(n, 2, 4))
    q *= np.sign(q[..., :1]) / np.linalg.norm(q, axis=-1, keepdims=True)  # unit, w >= 0, as the pairs' poses
    pose_a, pose_b = (np.concatenate([rng.normal(size=(n, 3)), q[:, i]], 1) for i in (0, 1))
    rel = join_pose(*relative_pose(pose_a[:, :3], pose_a[:, 3:], pose_b[:, :3], pose_b[:, 3:]))
    as_t = lambda a: torch.from_numpy(a).float()  # noqa: E731
    with torch.no_grad():
        steps = train_rpr.unrolled_steps(rpr, 3, as_t(pose_a), as_t(pose_b), as_t(rel), scene, latents)
        expected_start = as_t(pose_b)
        for k, (start, target, out) in enumerate(steps):
            torch.testing.assert_close(start, expected_start, atol=1e-5, rtol=0)
            s = start.double().numpy()
            want = rel if k == 0 else join_pose(*relative_pose(pose_a[:, :3], pose_a[:, 3:], s[:, :3], s[:, 3:]))
            np.testing.assert_allclose(target.numpy(), want, atol=1e-5)
            torch.testing.assert_close(out, rpr(start, scene, latents=latents))
            expected_start = rpr.refine_step(*latents, start, scene)
    assert len(steps) == 3 and not torch.equal(steps[1][0], steps[2][0])
    grad_steps = train_rpr.unrolled_steps(rpr.train(), 2, as_t(pose_a), as_t(pose_b), as_t(rel), scene, latents)
    assert grad_steps[1][0].grad_fn is None and grad_steps[1][2].grad_fn is not None

    run = _run_with_parents(smoke_run, tmp_path, "apr", "pae")
    ckpt = load_checkpoint(train_rpr.main(_variant(rpr={"unrolled_steps": 3}), tiny_dataset, run), "pae_rpr")
    history = ckpt["metrics"]["train_history"]
    assert history[-1]["loss"] < history[0]["loss"] and ckpt["train_config"]["stage"]["unrolled_steps"] == 3
    with pytest.raises(ValueError, match="unrolled_steps"):
        _variant(rpr={"unrolled_steps": 0})
