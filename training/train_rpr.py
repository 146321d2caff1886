"""``larpose train rpr``: the PAE-based RPR (reference ``main_iapr.py``, research notes §3.2).

Per training pair: query image a, encoded pose = b's pose (GT of b for CamNet pairs, the perturbed
pose for perturbed pairs), scene = a's ground-truth scene, target = relative_pose(a -> b), loss
CameraPoseLoss(s_x, s_q).

- ``visual_encoder="shared"``: the APR is frozen, so the query's image latents are the cached APR
  latents of the training images (test transform; the ground-truth scene's, as the reference selects
  with the GT scene in training) and the RPR transformer (+ the PAE if ``finetune_pae``) trains on
  them: no image is decoded during training.
- ``visual_encoder="tokens"``: as "shared", with the cached image tokens of the training images too.
- ``visual_encoder="paper"``: the RPR owns a copy of the APR, fine-tuned jointly on augmented images.

``unrolled_steps`` > 1: each pair also trains the steps that follow, from the RPR's own outputs.

``rpr_data`` (``--rpr-data``): the pairs and the latents they read come from another dataset's training
walks of the same scenes (RUN_DIR/cache/apr_latents_rpr_frames.pt), recorded as train_config["frames"].

Evaluated with ``training.evaluate.localize_frames``: the APR alone, then 1..eval_iterations
refinements. Writes RUN_DIR/rpr.pt (kind "pae_rpr") and RUN_DIR/rpr_metrics.json.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from pathlib import Path

import numpy as np
import torch

from models import pose_torch
from models.losses import CameraPoseLoss
from models.pae_rpr import PAERPR
from larpose.data.index import load_split
from larpose.data.scene_list import SceneList
from training.checkpoint import dataset_info, load_model
from training.datasets import FrameImages, Split, epoch_batches, load_dataset
from training.evaluate import headline, localize_frames, score
from training.loop import finish_stage, frozen, parent_record, run_epochs, run_stage, stage_header, train_config
from training.pairs import (
    Pairs,
    Perturbation,
    camnet_pairs_file,
    concat_pairs,
    fit_perturbation,
    flip_pairs,
    load_or_make_camnet_pairs,
    perturbed_pairs,
)
from training.profiles import PerturbationConfig, Profile
from training.apr_cache import MEMORY_KEY, apr_latents

log = logging.getLogger(__name__)
NAME = "rpr"


def perturbation_for(config: PerturbationConfig, latents: dict[str, np.ndarray], frames: Split) -> Perturbation:
    """The noise of perturbed pairs: fitted to the APR's errors on `frames` (the training images, or
    the validation split for "fit_val", with `latents` the APR's outputs over them) whose scene it
    recognises (times fit_scale; a wrong scene's estimate is in another scene's frame, and the PAE
    encodes the recognised scene at inference) or fixed."""
    if config.source == "fixed":
        return config.fixed
    known = latents["scene_pred"] == frames.scene_ids
    if not known.any():
        known = np.ones(len(frames), dtype=bool)
    est = latents["pose_pred"][known]
    fitted = fit_perturbation(est[:, :3], est[:, 3:], frames.labels.t[known], frames.labels.q[known],
                              scale_range=config.fixed.scale_range)
    return Perturbation(
        position_std_m=tuple(config.fit_scale * v for v in fitted.position_std_m),
        rotation_rms_deg=config.fit_scale * fitted.rotation_rms_deg,
        scale_range=fitted.scale_range,
    )


def unrolled_steps(rpr: PAERPR, steps: int, pose_a_b7: torch.Tensor, pose_b_b7: torch.Tensor, rel_b7: torch.Tensor,
                   scene_b: torch.Tensor, latents: tuple[torch.Tensor, torch.Tensor],
                   memory: torch.Tensor | None = None) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """[(encoded pose, target, RPR output)] of `steps` refinement steps of the queries (ground truth
    `pose_a_b7`) in sequence: the first from the pair's pose b with the pair's relative pose `rel_b7`
    as target; each later one from the pose the step before yields (detached), its target the relative
    pose from the query to it."""
    t_a, q_a = pose_torch.split_pose(pose_a_b7)
    out = []
    for k in range(steps):
        if k:
            pose_b_b7 = pose_torch.query_from_relative(pose_b_b7, out[-1][2]).detach()
            rel_b7 = pose_torch.join_pose(*pose_torch.relative_pose(t_a, q_a, *pose_torch.split_pose(pose_b_b7)))
        out.append((pose_b_b7, rel_b7, rpr(pose_b_b7, scene_b, latents=latents, memory=memory)))
    return out


def rpr_frames(frames_dir: Path, scene_list: SceneList) -> Split:
    """The training split of `frames_dir`, which must hold the scenes of `scene_list` in that order."""
    scene_list.check_dataset(frames_dir, "the APR's dataset")
    return Split.of(load_split(frames_dir, "train"), scene_list)


def main(profile: Profile, data_dir: str | Path, run_dir: str | Path, *, subset: float | None = None,
         overwrite: bool = False, rpr_data: str | Path | None = None) -> Path:
    """Train the RPR on the APR's training frames, or with `rpr_data` on that dataset's training
    frames (walks of the same scenes the APR never saw, so that their latents carry the errors of
    new images); validated and tested on `data_dir`."""
    frames = None if rpr_data is None else Path(rpr_data)
    # The train-config entry of the RPR's own frames (none when it trains on the APR's).
    extra_config = None if frames is None else {"frames": dataset_info(frames)}
    return run_stage(NAME, profile, data_dir, run_dir,
                     functools.partial(_train, frames_dir=frames, extra_config=extra_config), subset=subset,
                     overwrite=overwrite, parents=("apr", "pae"), extra_config=extra_config)


def _train(profile: Profile, data_dir: Path, run_dir: Path, subset: float | None, frames_dir: Path | None,
           extra_config: dict[str, dict[str, str]] | None) -> Path:
    start = time.perf_counter()
    config = train_config(profile, NAME, subset, extra_config)
    stage = profile.rpr
    scene_list, train, val, test = load_dataset(data_dir, subset, profile.seed, with_val=True)
    parents = parent_record(run_dir, "apr", "pae", data_dir=data_dir, scene_list=scene_list)
    if frames_dir is None:
        frames_dir, frames_name = data_dir, "train"
    else:
        train, frames_name = rpr_frames(frames_dir, scene_list), "rpr_frames"
    apr = frozen(load_model(run_dir / "apr.pt", "apr"))
    tokens = stage.model.uses_memory
    cached = apr_latents(run_dir, frames_name, apr, frames_dir, train, profile, with_memory=tokens)
    latents = {k: torch.from_numpy(v) for k, v in cached.items()}

    camnet = None
    pairs_file = None
    if stage.pairs in ("camnet", "both"):
        pairs_file = camnet_pairs_file(run_dir / "pairs", stage.camnet, profile.seed, train.labels)
        camnet = load_or_make_camnet_pairs(pairs_file, frames_dir, train.labels, scene_list, stage.camnet, profile.seed)
        log.info("rpr: %d CamNet pairs (%s)", len(camnet), pairs_file)
        if len(camnet) == 0 and stage.pairs == "camnet":
            raise ValueError(f"no CamNet pair passed the overlap rule ({pairs_file}); use pairs 'perturbed' or 'both'")
    perturbation = None
    if stage.pairs in ("perturbed", "both"):
        if stage.perturbation.source == "fit_val":
            if len(val) == 0:
                raise ValueError(f"perturbation source 'fit_val' needs a validation split; {data_dir} has none")
            perturbation = perturbation_for(stage.perturbation, apr_latents(run_dir, "val", apr, data_dir, val, profile),
                                            val)
        else:
            perturbation = perturbation_for(stage.perturbation, {k: v.numpy() for k, v in latents.items()}, train)
        log.info("rpr: perturbed pairs with %s", perturbation)

    torch.manual_seed(profile.seed)
    visual_encoder = load_model(run_dir / "apr.pt", "apr") if stage.model.visual_encoder == "paper" else None
    rpr = PAERPR(stage.model, load_model(run_dir / "pae.pt", "pae"), visual_encoder)
    for p in rpr.pae.parameters():
        p.requires_grad_(stage.finetune_pae)
    if stage.model.translation_residual:
        rpr.apr_head_x.load_state_dict(apr.regressor_head_t.state_dict())
    loss = CameraPoseLoss(learnable=True, s_x=stage.s_x, s_q=stage.s_q)
    images = FrameImages(frames_dir, train.labels, profile.image, profile.seed)

    @functools.lru_cache(maxsize=1)
    def epoch_pairs(epoch: int) -> Pairs:
        rng = np.random.default_rng([profile.seed, epoch, 11])
        parts = []
        if camnet is not None and len(camnet):
            parts.append(flip_pairs(camnet, rng.random(len(camnet)) < stage.flip_probability))
        if perturbation is not None:
            parts.append(perturbed_pairs(train.labels, train.scene_ids, perturbed_rows(rng), perturbation, rng))
        return concat_pairs(parts)

    def perturbed_rows(rng: np.random.Generator) -> np.ndarray:
        if camnet is None or len(camnet) == 0:
            return np.tile(np.arange(len(train)), stage.perturbed_per_image)
        count = round(stage.perturbed_share / (1 - stage.perturbed_share) * len(camnet))
        return rng.integers(0, len(train), size=count)

    def batches(epoch: int) -> list[np.ndarray]:
        return epoch_batches(len(epoch_pairs(epoch)), stage.optim.batch_size, profile.seed, epoch,
                             stage.optim.max_steps_per_epoch)

    def step(rows: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        batch = epoch_pairs(epoch).select(rows)
        pose_b = torch.from_numpy(batch.pose_b).float()
        scene = torch.from_numpy(batch.scene_id)
        memory = None
        if stage.model.visual_encoder != "paper":
            a = torch.from_numpy(batch.index_a)
            memory = latents[MEMORY_KEY][a].float() if tokens else None
            z_img = (latents["z_x_gt"][a], latents["z_q_gt"][a])
        else:
            z_img = rpr.encode_image(images.train_batch(batch.index_a, epoch), scene)
        steps = unrolled_steps(rpr, stage.unrolled_steps, torch.from_numpy(batch.pose_a).float(), pose_b,
                               torch.from_numpy(batch.rel).float(), scene, z_img, memory)
        total, l_x, l_q = (torch.stack(parts).mean() for parts in zip(*(loss(rel, target) for _, target, rel in steps)))
        return {"loss": total, "l_x": l_x, "l_q": l_q}

    components = {"pae": dataclasses.asdict(rpr.pae.config),
                  "visual_encoder": dataclasses.asdict(visual_encoder.config) if visual_encoder is not None else None}
    header = stage_header(
        "pae_rpr", stage.model, scene_list, data_dir, config, parents=parents,
        components=components,
        perturbation=dataclasses.asdict(perturbation) if perturbation is not None else None,
        pairs_file=pairs_file.name if pairs_file is not None else None,
    )
    result = run_epochs(
        run_dir=run_dir,
        name=NAME,
        header=header,
        model=rpr,
        loss_module=loss,
        optim=stage.optim,
        seed=profile.seed,
        batches=batches,
        step=step,
    )
    test_images = FrameImages(data_dir, test.labels, profile.image)
    reads_apr = stage.model.visual_encoder != "paper"
    test_latents = apr_latents(run_dir, "test", apr, data_dir, test, profile, with_memory=tokens) if reads_apr else None
    estimates = localize_frames(apr, rpr, test_images, np.arange(len(test)), stage.eval_iterations,
                                profile.eval_batch_size, desc="rpr test", apr_outputs=test_latents)
    metrics = {"test": score(estimates, test, scene_list),
               "pairs": {"camnet": len(camnet) if camnet is not None else 0,
                         "perturbed_per_epoch": len(epoch_pairs(0)) - (len(camnet) if camnet is not None else 0)}}
    for name, (pos, rot) in headline(metrics["test"]).items():
        log.info("rpr test, %s: mean of medians %.3f m, %.2f deg", name, pos, rot)
    return finish_stage(run_dir, NAME, result, metrics, time.perf_counter() - start)
