"""``larpose train apr``: the multi-scene MS-Transformer APR (reference MST ``main.py``).

Loss: CameraPoseLoss (learnable s_x, s_q) on the pose decoded from the ground-truth scene's latents,
plus the scene NLL. Train transform with augmentation; evaluated on the test split with the argmax
scene (the same pass fills the test-split APR cache, training.apr_cache). Writes RUN_DIR/apr.pt,
RUN_DIR/apr_metrics.json and RUN_DIR/cache/apr_latents_test.pt.
"""

from __future__ import annotations

import functools
import logging
import time
from pathlib import Path

import numpy as np
import torch

from larpose.pose import normalize_quat
from models.losses import CameraPoseLoss, scene_nll_loss
from models.ms_transformer import MSTransformer
from training.apr_cache import shared_apr_latents, write_apr_latents
from training.datasets import FrameImages, epoch_batches, load_dataset
from training.evaluate import headline, score
from training.feature_cache import backbone_features, batch_maps, epoch_views
from training.loop import autocast_dtype, finish_stage, frozen, run_epochs, run_stage, stage_header, train_config
from training.profiles import Profile

log = logging.getLogger(__name__)
NAME = "apr"


def main(profile: Profile, data_dir: str | Path, run_dir: str | Path, *, subset: float | None = None,
         overwrite: bool = False) -> Path:
    return run_stage(NAME, profile, data_dir, run_dir, _train, subset=subset, overwrite=overwrite)


def _train(profile: Profile, data_dir: Path, run_dir: Path, subset: float | None) -> Path:
    start = time.perf_counter()
    torch.manual_seed(profile.seed)
    stage = profile.apr
    scene_list, train, test = load_dataset(data_dir, subset, profile.seed)
    config = stage.model_config(len(scene_list))
    model = MSTransformer.build(config)
    loss = CameraPoseLoss(learnable=True, s_x=stage.s_x, s_q=stage.s_q)
    images = FrameImages(data_dir, train.labels, profile.image, profile.seed)
    poses = torch.from_numpy(train.poses)
    scenes = torch.from_numpy(train.scene_ids)
    cached = stage.backbone in ("frozen", "tune_last")
    if cached:
        frozen(model.backbone)
        # tune_last computes the position map from the orientation map every step: only the latter is cached.
        names = (config.feature_rot,) if stage.backbone == "tune_last" else (config.feature_t, config.feature_rot)
        maps = backbone_features(run_dir, model, images, stage.feature_views, profile.eval_batch_size, names)
    if stage.backbone == "tune_last":
        for module in model.backbone.stages_after(config.feature_rot):
            for p in module.parameters():
                p.requires_grad_(True)
    # The backbone's batch-norm statistics stay ImageNet's (eval mode) unless the whole backbone is fine-tuned.
    train_modules = [model] if stage.backbone == "finetune" else [
        module for name, module in model.named_children() if name != "backbone"]

    def batches(epoch: int) -> list[np.ndarray]:
        return epoch_batches(len(train), stage.optim.batch_size, profile.seed, epoch, stage.optim.max_steps_per_epoch)

    @functools.lru_cache(maxsize=1)
    def views_of_rows(epoch: int) -> np.ndarray:
        return epoch_views(profile.seed, epoch, len(train), stage.feature_views)

    def forward(rows: np.ndarray, epoch: int):
        if not cached:
            return model(images.train_batch(rows, epoch), scenes[rows])
        batch = batch_maps(maps, views_of_rows(epoch), rows)
        if stage.backbone == "tune_last":
            batch.update(model.backbone.features_from(config.feature_rot, batch[config.feature_rot], (config.feature_t,)))
        return model.decode(model.encode_maps(batch), scenes[rows])

    forward_dtype = autocast_dtype(stage.precision)

    def step(rows: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        with torch.autocast("cpu", dtype=forward_dtype, enabled=forward_dtype != torch.float32):
            out = forward(rows, epoch)
        pose_loss, l_x, l_q = loss(out.pose.float(), poses[rows])
        nll = scene_nll_loss(out.scene_logp.float(), scenes[rows])
        return {"loss": pose_loss + stage.scene_loss_weight * nll, "pose_loss": pose_loss, "l_x": l_x, "l_q": l_q,
                "scene_nll": nll}

    result = run_epochs(
        run_dir=run_dir,
        name=NAME,
        header=stage_header("apr", config, scene_list, data_dir, train_config(profile, NAME, subset)),
        model=model,
        loss_module=loss,
        optim=stage.optim,
        seed=profile.seed,
        batches=batches,
        step=step,
        train_modules=train_modules,
    )
    test_images = FrameImages(data_dir, test.labels, profile.image)
    latents = shared_apr_latents(run_dir, "test", model, test_images, test, profile.eval_batch_size,
                                 with_memory=profile.rpr.model.uses_memory)  # what a "tokens" RPR reads
    t, q = latents["pose_pred"][:, :3], normalize_quat(latents["pose_pred"][:, 3:].astype(np.float64))
    estimates = {"apr": np.concatenate([t, q], axis=-1).astype(np.float64), "scene": latents["scene_pred"]}
    metrics = {"test": score(estimates, test, scene_list), "forward_dtype": str(forward_dtype).removeprefix("torch.")}
    log.info("apr test: mean of medians %.3f m, %.2f deg", *headline(metrics["test"])["apr"])
    final = finish_stage(run_dir, NAME, result, metrics, time.perf_counter() - start)
    write_apr_latents(run_dir, "test", test, profile, latents)  # the PAE stage evaluates on these
    return final
