"""``larpose train pae``: the pose auto-encoder, a student of the frozen APR (reference
``main_learn_multiscene_pose_encoding.py``, research notes §1.5).

The frozen APR's outputs over the training images (test transform, no augmentation, as the
reference) are computed once and cached in RUN_DIR/cache/ (training.apr_cache); the PAE then
trains on the cache.
Loss: MSE(z_x, z_x^APR) + MSE(z_q, z_q^APR) + pae_pose_loss_weight * CameraPoseLoss(APR heads(z), GT),
the heads frozen but passing gradients to the PAE. Writes RUN_DIR/pae.pt and pae_metrics.json.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from models import pose_torch
from models.losses import CameraPoseLoss
from models.pose_autoencoder import PoseAutoEncoder
from training.apr_cache import apr_latents
from training.checkpoint import load_model
from training.datasets import epoch_batches, load_dataset
from training.evaluate import evaluate_pae, headline
from training.loop import finish_stage, frozen, parent_record, run_epochs, run_stage, stage_header, train_config
from training.profiles import Profile

log = logging.getLogger(__name__)
NAME = "pae"
def main(profile: Profile, data_dir: str | Path, run_dir: str | Path, *, subset: float | None = None,
         overwrite: bool = False) -> Path:
    return run_stage(NAME, profile, data_dir, run_dir, _train, subset=subset, overwrite=overwrite, parents=("apr",))


def _train(profile: Profile, data_dir: Path, run_dir: Path, subset: float | None) -> Path:
    start = time.perf_counter()
    torch.manual_seed(profile.seed)
    stage = profile.pae
    scene_list, train, test = load_dataset(data_dir, subset, profile.seed)
    parents = parent_record(run_dir, "apr", data_dir=data_dir, scene_list=scene_list)
    apr = frozen(load_model(run_dir / "apr.pt", "apr"))
    # With the image tokens a "tokens" RPR reads, so that its stage finds this pass's cache.
    latents = apr_latents(run_dir, "train", apr, data_dir, train, profile, with_memory=profile.rpr.model.uses_memory)
    cache = {k: torch.from_numpy(v) for k, v in latents.items()}
    config = stage.model_config(len(scene_list), apr.config.d_model)
    torch.manual_seed(profile.seed)
    pae = PoseAutoEncoder(config)
    loss = CameraPoseLoss(learnable=True, s_x=stage.s_x, s_q=stage.s_q)
    gt_pose = torch.from_numpy(train.poses)
    if stage.pae_input == "ground_truth":
        inputs, scenes = gt_pose, torch.from_numpy(train.scene_ids)
        target_x, target_q = cache["z_x_gt"], cache["z_q_gt"]
    else:
        # The estimate as the refiner and evaluate_pae read it, its quaternion normalised: the raw one's norm
        # is whatever the APR heads learnt (a median of 24 for the 96-walk APR), not a rotation's.
        inputs, scenes = pose_torch.normalize_pose(cache["pose_pred"]), cache["scene_pred"]
        target_x, target_q = cache["z_x_pred"], cache["z_q_pred"]

    def batches(epoch: int) -> list[np.ndarray]:
        return epoch_batches(len(train), stage.optim.batch_size, profile.seed, epoch, stage.optim.max_steps_per_epoch)

    def step(rows: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        z_x, z_q = pae(inputs[rows], scenes[rows])
        mse_x = F.mse_loss(z_x, target_x[rows])
        mse_q = F.mse_loss(z_q, target_q[rows])
        pose_loss, l_x, l_q = loss(apr.forward_heads(z_x, z_q), gt_pose[rows])
        return {"loss": mse_x + mse_q + stage.pae_pose_loss_weight * pose_loss, "latent_mse": (mse_x + mse_q) / 2,
                "pose_loss": pose_loss, "l_x": l_x, "l_q": l_q}

    result = run_epochs(
        run_dir=run_dir,
        name=NAME,
        header=stage_header("pae", config, scene_list, data_dir, train_config(profile, NAME, subset), parents=parents),
        model=pae,
        loss_module=loss,
        optim=stage.optim,
        seed=profile.seed,
        batches=batches,
        step=step,
    )
    test_latents = apr_latents(run_dir, "test", apr, data_dir, test, profile)
    metrics = {"test": evaluate_pae(apr, pae, test_latents, test, scene_list)}
    for name, (pos, rot) in headline(metrics["test"]).items():
        log.info("pae test, %s: mean of medians %.3f m, %.2f deg, latent MSE %.4g", name, pos, rot,
                 metrics["test"][name]["latent_mse"])
    return finish_stage(run_dir, NAME, result, metrics, time.perf_counter() - start)
