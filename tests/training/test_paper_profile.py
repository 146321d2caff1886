"""The `paper` recipe (224 px, 6/6 layers, CamNet pairs, the RPR's own fine-tuned MS-Transformer,
the PAE fine-tuned inside the RPR) runs through apr -> pae -> rpr: each optimisation cut to one
step of two, so only the recipe's code path is exercised, not its training length."""

import dataclasses

import pytest

torch = pytest.importorskip("torch")

from training import train_apr, train_pae, train_rpr  # noqa: E402
from training.checkpoint import load_checkpoint  # noqa: E402
from training.profiles import PAPER  # noqa: E402


def _one_step(stage):
    return dataclasses.replace(stage, optim=dataclasses.replace(stage.optim, batch_size=2, epochs=1,
                                                                  max_steps_per_epoch=1))


def test_paper_recipe_runs_every_stage(tiny_dataset, tmp_path):
    profile = dataclasses.replace(PAPER, apr=_one_step(PAPER.apr), pae=_one_step(PAPER.pae),
                                  rpr=dataclasses.replace(_one_step(PAPER.rpr), eval_iterations=1),
                                  eval_batch_size=8, num_threads=1)
    run = tmp_path / "run"
    for module in (train_apr, train_pae, train_rpr):
        module.main(profile, tiny_dataset, run)

    apr = load_checkpoint(run / "apr.pt", "apr")
    assert apr["train_config"]["profile"] == "paper" and apr["train_config"]["image"]["crop"] == 224
    assert apr["model_config"]["enc_layers_t"] == 6 and apr["model_config"]["dec_layers_rot"] == 6
    rpr = load_checkpoint(run / "rpr.pt", "pae_rpr")
    assert rpr["model_config"]["visual_encoder"] == "paper" and rpr["components"]["visual_encoder"] is not None
    assert rpr["pairs_file"] is not None and rpr["perturbation"] is None  # CamNet pairs only
    assert rpr["train_config"]["stage"]["finetune_pae"] is True
    pae_params = {k for k in rpr["state_dict"] if k.startswith("pae.")}
    pae = load_checkpoint(run / "pae.pt", "pae")["state_dict"]
    assert any(not torch.equal(rpr["state_dict"][k], pae[k.removeprefix("pae.")]) for k in pae_params)
    test = rpr["metrics"]["test"]
    assert set(test) >= {"apr", "refined_1"}
    assert all(test[m]["mean_of_medians"]["position_m"] >= 0 for m in ("apr", "refined_1"))
