"""``larpose train pae``: the pose auto-encoder, a student of the frozen APR (reference
``main_learn_multiscene_pose_encoding.py``, research notes §1.5).

The frozen APR's outputs over the training images (test transform, no augmentation, as the
reference) are computed once and cached in RUN_DIR/cache/; the PAE then trains on the cache.
Loss: MSE(z_x, z_x^APR) + MSE(z_q, z_q^APR) + pae_pose_loss_weight * CameraPoseLoss(APR heads(z), GT),
the heads frozen but passing gradients to the PAE. Writes RUN_DIR/pae.pt and pae_metrics.json.
"""

from __future__ import annotations

import hashlib
import io
import logging
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from larpose.fsio import atomic_write_bytes

from models.losses import CameraPoseLoss
from models.ms_transformer import MSTransformer
from models.pose_autoencoder import PAEConfig, PoseAutoEncoder
from training.checkpoint import load_checkpoint
from training.datasets import FrameImages, Split, epoch_batches, inference_batches, load_dataset
from training.evaluate import evaluate_pae, headline
from training.loop import (
    existing_final,
    file_sha256,
    finish_stage,
    parent_record,
    run_epochs,
    stage_header,
    torch_threads,
    train_config,
)
from training.profiles import Profile
from training.train_apr import load_apr

log = logging.getLogger(__name__)
NAME = "pae"
LATENT_KEYS = ("pose_pred", "scene_pred", "z_x_pred", "z_q_pred", "z_x_gt", "z_q_gt")


@torch.no_grad()
def compute_apr_latents(apr: MSTransformer, images: FrameImages, split: Split, batch_size: int,
                        desc: str = "apr latents") -> dict[str, np.ndarray]:
    """The frozen APR over every frame of `split` (test transform):
    pose_pred (N, 7) raw pose of the argmax scene, scene_pred (N,) int64, z_*_pred (N, d) that
    scene's latents, z_*_gt (N, d) the ground-truth scene's latents (float32)."""
    apr.eval()
    chunks: dict[str, list[np.ndarray]] = {k: [] for k in LATENT_KEYS}
    gt = torch.from_numpy(split.scene_ids)
    for rows in tqdm(inference_batches(len(split), batch_size), desc=desc, unit="batch", leave=False):
        latents = apr.encode(images.test_batch(rows))
        pred = latents.scene_logp.argmax(dim=1)
        for suffix, scene in (("pred", pred), ("gt", gt[rows])):
            index = scene[:, None, None].expand(-1, 1, latents.latent_x_all.shape[-1])
            z_x = torch.gather(latents.latent_x_all, 1, index)[:, 0]
            z_q = torch.gather(latents.latent_q_all, 1, index)[:, 0]
            chunks[f"z_x_{suffix}"].append(z_x.numpy())
            chunks[f"z_q_{suffix}"].append(z_q.numpy())
            if suffix == "pred":
                chunks["pose_pred"].append(apr.forward_heads(z_x, z_q).numpy())
        chunks["scene_pred"].append(pred.numpy())
    return {k: np.concatenate(v) for k, v in chunks.items()}


def _cache_key(apr_path: Path, split: Split, profile: Profile) -> str:
    digest = hashlib.sha256(file_sha256(apr_path).encode())
    digest.update("\n".join(split.labels.img_path.tolist()).encode())
    digest.update(repr((profile.image.resize, profile.image.crop, profile.image.mean, profile.image.std)).encode())
    return digest.hexdigest()


def apr_latents(run_dir: Path, split_name: str, apr: MSTransformer, data_dir: Path, split: Split,
                profile: Profile) -> dict[str, np.ndarray]:
    """compute_apr_latents, cached in RUN_DIR/cache/apr_latents_<split>.pt (keyed by the APR
    checkpoint's sha256, the frames and the input size; recomputed when any differs)."""
    path = run_dir / "cache" / f"apr_latents_{split_name}.pt"
    key = _cache_key(run_dir / "apr.pt", split, profile)
    if path.is_file():
        cached = torch.load(path, map_location="cpu", weights_only=True)
        if cached.get("key") == key:
            return {k: cached[k].numpy() for k in LATENT_KEYS}
    images = FrameImages(data_dir, split.labels, profile.image)
    latents = compute_apr_latents(apr, images, split, profile.eval_batch_size, desc=f"apr latents ({split_name})")
    buffer = io.BytesIO()
    torch.save(dict({k: torch.from_numpy(v) for k, v in latents.items()}, key=key), buffer)
    atomic_write_bytes(path, buffer.getvalue())
    return latents


def load_pae(path: Path) -> PoseAutoEncoder:
    ckpt = load_checkpoint(path, "pae")
    pae = PoseAutoEncoder(PAEConfig(**ckpt["model_config"]))
    pae.load_state_dict(ckpt["state_dict"])
    return pae.eval()


def main(profile: Profile, data_dir: str | Path, run_dir: str | Path, *, subset: float | None = None,
         overwrite: bool = False) -> Path:
    data_dir, run_dir = Path(data_dir), Path(run_dir)
    kept = existing_final(run_dir, NAME, overwrite, train_config(profile, NAME, subset), data_dir, parents=("apr",))
    if kept is not None:
        return kept
    with torch_threads(profile.num_threads):
        return _train(profile, data_dir, run_dir, subset)


def _train(profile: Profile, data_dir: Path, run_dir: Path, subset: float | None) -> Path:
    start = time.perf_counter()
    torch.manual_seed(profile.seed)
    stage = profile.pae
    scene_list, train, test = load_dataset(data_dir, subset, profile.seed)
    parents = parent_record(run_dir, "apr", data_dir=data_dir, scene_list=scene_list)
    apr = load_apr(run_dir / "apr.pt")
    for p in apr.parameters():
        p.requires_grad_(False)
    cache = {k: torch.from_numpy(v) for k, v in apr_latents(run_dir, "train", apr, data_dir, train, profile).items()}
    config = stage.model_config(len(scene_list), apr.config.d_model)
    torch.manual_seed(profile.seed)
    pae = PoseAutoEncoder(config)
    loss = CameraPoseLoss(learnable=True, s_x=stage.s_x, s_q=stage.s_q)
    gt_pose = torch.from_numpy(train.poses)
    if stage.pae_input == "ground_truth":
        inputs, scenes = gt_pose, torch.from_numpy(train.scene_ids)
        target_x, target_q = cache["z_x_gt"], cache["z_q_gt"]
    else:
        inputs, scenes = cache["pose_pred"], cache["scene_pred"]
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
        name=NAME,
        last_path=run_dir / f"{NAME}_last.pt",
        header=stage_header("pae", config, scene_list, data_dir, train_config(profile, NAME, subset), parents=parents),
        model=pae,
        loss_module=loss,
        train_modules=[pae],
        params=list(pae.parameters()) + list(loss.parameters()),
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
