"""``larpose train baselines``: the paper's Table 1 baselines on CamNet pairs (reference ``main_rpr.py``).

- image_rpr (models.baselines.ImageRPR): siamese CNN on the query image a and the reference image b,
  each augmented independently.
- concat_pae_rpr (models.baselines.ConcatPAERPR): the query image a and the PAE latents of b's GT
  pose; the PAE is frozen (the paper: "a pre-trained PAE ... with its weights frozen").

Target relative_pose(a -> b), CameraPoseLoss(s_x, s_q), flip augmentation. At test time the
reference frame is the training frame nearest the APR estimate (reference ``get_closest_sample``),
regressed once. Writes RUN_DIR/image_rpr.pt, concat_pae_rpr.pt, their metrics and
RUN_DIR/baselines_metrics.json (APR alone and both baselines).
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch import nn

from larpose.fsio import atomic_write_json
from models.baselines import ConcatPAERPR, ImageRPR
from models.losses import CameraPoseLoss
from training import distributed
from training.apr_cache import apr_latents
from training.checkpoint import load_checkpoint, load_model
from training.datasets import FrameImages, epoch_batches, load_dataset
from training.evaluate import evaluate_retrieval_rpr, headline, localize_frames, score
from training.loop import (
    existing_final,
    finish_stage,
    frozen,
    parent_record,
    run_epochs,
    stage_header,
    torch_threads,
    train_config,
)
from training.pairs import Pairs, camnet_pairs_file, flip_pairs, load_or_make_camnet_pairs
from training.profiles import Profile

log = logging.getLogger(__name__)
NAMES = ("image_rpr", "concat_pae_rpr")
METRICS_FILE = "baselines_metrics.json"


def main(profile: Profile, data_dir: str | Path, run_dir: str | Path, *, subset: float | None = None,
         overwrite: bool = False) -> Path:
    """Train (or keep) both baselines, then write RUN_DIR/baselines_metrics.json; returns its path."""
    data_dir, run_dir = Path(data_dir), Path(run_dir)
    with torch_threads(profile.num_threads):
        return _train_all(profile, data_dir, run_dir, subset, overwrite)


def _train_all(profile: Profile, data_dir: Path, run_dir: Path, subset: float | None, overwrite: bool) -> Path:
    stage = profile.baselines
    scene_list, train, test = load_dataset(data_dir, subset, profile.seed)
    apr = load_model(run_dir / "apr.pt", "apr")
    train_images = FrameImages(data_dir, train.labels, profile.image, profile.seed)
    test_images = FrameImages(data_dir, test.labels, profile.image)
    test_rows = np.arange(len(test))
    apr_estimates = None
    pairs = None
    summaries = {}
    for name in NAMES:
        parents = ("apr",) if name == "image_rpr" else ("apr", "pae")
        kept = existing_final(run_dir, name, overwrite, train_config(profile, "baselines", subset), data_dir,
                              parents=parents)
        if kept is not None:
            summaries.update(load_checkpoint(kept)["metrics"]["test"])
            continue
        start = time.perf_counter()
        if pairs is None:
            pairs_file = camnet_pairs_file(run_dir / "pairs", stage.camnet, profile.seed, train.labels)
            pairs = load_or_make_camnet_pairs(pairs_file, data_dir, train.labels, scene_list, stage.camnet, profile.seed)
            if len(pairs) == 0:
                raise ValueError(f"no CamNet pair passed the overlap rule ({pairs_file}): cannot train the baselines")
        if apr_estimates is None:
            cached = apr_latents(run_dir, "test", apr, data_dir, test, profile)  # written by the APR stage
            apr_estimates = localize_frames(apr, None, test_images, test_rows, 0, profile.eval_batch_size,
                                            desc="apr test", apr_outputs=cached)
        torch.manual_seed(profile.seed)
        loss = CameraPoseLoss(learnable=True, s_x=stage.s_x, s_q=stage.s_q)
        if name == "image_rpr":
            model: nn.Module = ImageRPR.build(stage.image_rpr)
            config = stage.image_rpr

            def forward(batch: Pairs, epoch: int, model=model) -> torch.Tensor:
                return model(train_images.train_batch(batch.index_a, epoch, salt=0),
                             train_images.train_batch(batch.index_b, epoch, salt=1))

            def relative(query: torch.Tensor, ref: np.ndarray, scene: np.ndarray, model=model) -> torch.Tensor:
                return model(query, train_images.test_batch(ref))
        else:
            pae = frozen(load_model(run_dir / "pae.pt", "pae"))
            model = ConcatPAERPR.build(stage.concat_pae_rpr, pae)
            config = stage.concat_pae_rpr

            def forward(batch: Pairs, epoch: int, model=model) -> torch.Tensor:
                return model(train_images.train_batch(batch.index_a, epoch), torch.from_numpy(batch.pose_b).float(),
                             torch.from_numpy(batch.scene_id))

            def relative(query: torch.Tensor, ref: np.ndarray, scene: np.ndarray, model=model) -> torch.Tensor:
                return model(query, torch.from_numpy(train.poses[ref]), torch.from_numpy(scene))

        result = _train(name, run_dir, profile, model, loss, forward, pairs,
                        stage_header(name, config, scene_list, data_dir, train_config(profile, "baselines", subset),
                                     parents=parent_record(run_dir, *parents, data_dir=data_dir,
                                                           scene_list=scene_list),
                                     components={"pae": _pae_config(run_dir) if name == "concat_pae_rpr" else None}))
        model.eval()
        estimates = {"apr": apr_estimates["apr"], name: evaluate_retrieval_rpr(
            apr_estimates, relative, test_images, test_rows, train, profile.eval_batch_size, desc=f"{name} test")}
        metrics = {"test": score(estimates, test, scene_list)}
        log.info("%s test: mean of medians %.3f m, %.2f deg", name, *headline(metrics["test"])[name])
        finish_stage(run_dir, name, result, metrics, time.perf_counter() - start)
        summaries.update(metrics["test"])
    path = run_dir / METRICS_FILE
    if distributed.is_primary():
        atomic_write_json(path, {"test": summaries})
    return path


def _pae_config(run_dir: Path) -> dict:
    return load_checkpoint(run_dir / "pae.pt", "pae")["model_config"]


def _train(name: str, run_dir: Path, profile: Profile, model: nn.Module, loss: CameraPoseLoss,
           forward: Callable[[Pairs, int], torch.Tensor], pairs: Pairs, header: dict):
    stage = profile.baselines

    @functools.lru_cache(maxsize=1)
    def epoch_pairs(epoch: int) -> Pairs:
        rng = np.random.default_rng([profile.seed, epoch, 13])
        return flip_pairs(pairs, rng.random(len(pairs)) < stage.flip_probability)

    def batches(epoch: int) -> list[np.ndarray]:
        return epoch_batches(len(pairs), stage.optim.batch_size, profile.seed, epoch, stage.optim.max_steps_per_epoch)

    def step(rows: np.ndarray, epoch: int) -> dict[str, torch.Tensor]:
        batch = epoch_pairs(epoch).select(rows)
        total, l_x, l_q = loss(forward(batch, epoch), torch.from_numpy(batch.rel).float())
        return {"loss": total, "l_x": l_x, "l_q": l_q}

    return run_epochs(
        run_dir=run_dir,
        name=name,
        header=header,
        model=model,
        loss_module=loss,
        optim=stage.optim,
        seed=profile.seed,
        batches=batches,
        step=step,
    )
