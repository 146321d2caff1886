"""The epoch loop every stage uses: seeded, resumable, with a progress bar.

After each epoch the loop writes ``RUN_DIR/<stage>_last.pt`` atomically (weights, optimizer,
scheduler, loss weights, history). A later call with the same configuration (the number of epochs
may grow) resumes after the last completed epoch. Each epoch reseeds torch (dropout) from
(seed, epoch); batch order and augmentations are seeded per epoch too, so a resumed run computes
what an uninterrupted one would.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from larpose.data.scene_list import SceneList
from larpose.errors import CheckpointError
from larpose.fsio import atomic_write_json
from larpose.provenance import dataset_labels_hash, file_sha256
from training import distributed
from training.checkpoint import (
    check_same_dataset,
    dataset_info,
    load_checkpoint,
    save_checkpoint,
    versions,
)
from training.profiles import OptimConfig, Profile

log = logging.getLogger(__name__)

StepFn = Callable[[np.ndarray, int], dict[str, torch.Tensor]]
"""(batch, epoch) -> scalars; "loss" is minimised, the others are logged (epoch means)."""


@dataclass
class TrainResult:
    """What a finished loop leaves: the checkpoint dict (without metrics) and the per-epoch history."""

    checkpoint: dict[str, Any]
    history: list[dict[str, float]] = field(default_factory=list)
    resumed_from_epoch: int = 0


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run with n torch CPU threads, then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def autocast_dtype(precision: str) -> torch.dtype:
    """The dtype a stage's ``precision`` trains its forward in: "auto" is bfloat16 only where the CPU computes
    it natively (AVX512-BF16 or AMX tiles), since elsewhere torch emulates it many times slower."""
    if precision == "auto":
        native = torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported()
        return torch.bfloat16 if native else torch.float32
    return {"float32": torch.float32, "bfloat16": torch.bfloat16}[precision]


def epoch_torch_seed(seed: int, epoch: int) -> int:
    return int(np.random.SeedSequence([seed, epoch, 7]).generate_state(1, dtype=np.uint64)[0])


def make_optimizer(params: Sequence[nn.Parameter],
                   optim: OptimConfig) -> tuple[torch.optim.Adam, torch.optim.lr_scheduler.StepLR]:
    """Adam(lr, eps, weight_decay) and StepLR(lr_step_epochs, lr_gamma), stepped once per epoch."""
    params = [p for p in params if p.requires_grad]
    if not params:
        raise ValueError("nothing to train: every parameter is frozen")
    optimizer = torch.optim.Adam(params, lr=optim.lr, eps=optim.eps, weight_decay=optim.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=optim.lr_step_epochs, gamma=optim.lr_gamma)
    return optimizer, scheduler


def resume_key(train_config: dict[str, Any]) -> dict[str, Any]:
    """The part of a train config a resumed run must share: all of it except the epoch count."""
    key = copy.deepcopy(train_config)
    key.get("stage", {}).get("optim", {}).pop("epochs", None)
    return key


def frozen(module: nn.Module) -> nn.Module:
    """`module` in eval mode (batch-norm statistics fixed, no dropout) with every parameter's
    requires_grad off (the optimizer of run_epochs skips them). run_epochs leaves it in eval mode
    unless it is one of the `train_modules`."""
    for p in module.parameters():
        p.requires_grad_(False)
    return module.eval()


def run_stage(name: str, profile: Profile, data_dir: str | Path, run_dir: str | Path,
              train: Callable[[Profile, Path, Path, float | None], Path], *, subset: float | None,
              overwrite: bool, parents: Sequence[str] = (), extra_config: dict[str, Any] | None = None) -> Path:
    """A stage's ``main``: RUN_DIR/<name>.pt as it is when finished with this configuration (the
    train config plus `extra_config`), data and parent checkpoints (existing_final), else
    `train(profile, data_dir, run_dir, subset)` under the profile's torch thread count. Returns the
    final checkpoint's path."""
    data_dir, run_dir = Path(data_dir), Path(run_dir)
    config = train_config(profile, name, subset, extra_config)
    kept = existing_final(run_dir, name, overwrite, config, data_dir, parents=parents)
    if kept is not None:
        return kept
    with torch_threads(profile.num_threads):
        return train(profile, data_dir, run_dir, subset)


def run_epochs(
    *,
    run_dir: Path,
    name: str,
    header: dict[str, Any],
    model: nn.Module,
    loss_module: nn.Module,
    optim: OptimConfig,
    seed: int,
    batches: Callable[[int], Sequence[np.ndarray]],
    step: StepFn,
    train_modules: Sequence[nn.Module] | None = None,
) -> TrainResult:
    """Train `optim.epochs` epochs, each saved to RUN_DIR/<name>_last.pt (resumed from there if it
    holds earlier epochs).

    header: the checkpoint fields fixed for the stage (kind, model_config, scenes, dataset,
    train_config, versions and any extras); model: saved as "state_dict"; loss_module: its
    learnable weights saved as "loss_state". The optimizer updates the parameters of `model` that
    require grad, then the loss's. train_modules (default: [model]): put in train mode each epoch
    (every other module stays as the caller set it, e.g. frozen parts in eval mode).
    batches(epoch): that epoch's batches, each the row indices of its samples; step(rows, epoch):
    the losses of one batch. In a process group (training.distributed) each rank trains on its
    share of the rows of every batch, with gradients averaged over the ranks, so N processes take
    the steps one process takes; only rank 0 writes.
    """
    header = dict(header, **distributed.header_record())
    last_path = run_dir / f"{name}_last.pt"
    params = [p for p in model.parameters() if p.requires_grad] + list(loss_module.parameters())
    optimizer, scheduler = make_optimizer(params, optim)
    start_epoch, total_steps, history = 0, 0, []
    if last_path.is_file():
        ckpt = load_checkpoint(last_path, header["kind"])
        if (resume_key(ckpt["train_config"]) != resume_key(header["train_config"]) or ckpt["dataset"] != header["dataset"]
                or ckpt.get("parents") != header.get("parents")):
            raise CheckpointError(last_path, "holds a run with another configuration or dataset; "
                                             "pass --overwrite to restart")
        distributed.check_resumable(ckpt, last_path)
        model.load_state_dict(ckpt["state_dict"])
        loss_module.load_state_dict(ckpt["loss_state"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, total_steps, history = ckpt["epoch"], ckpt["step"], list(ckpt["history"])
        log.info("%s: resuming after epoch %d of %d (%s)", name, start_epoch, optim.epochs, last_path)
    checkpoint = None
    for epoch in range(start_epoch, optim.epochs):
        torch.manual_seed(distributed.rank_seed(epoch_torch_seed(seed, epoch)))
        for module in train_modules or [model]:
            module.train()
        all_batches = batches(epoch)
        epoch_batches = distributed.shard(all_batches)
        sums: dict[str, float] = {}
        start = time.perf_counter()
        bar = tqdm(epoch_batches, desc=f"{name} {epoch + 1}/{optim.epochs}", unit="step", leave=False,
                   disable=not distributed.is_primary())
        for i, rows in enumerate(bar, 1):
            scalars = step(rows, epoch)
            loss = scalars["loss"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"{name}: loss became {loss.item()} at epoch {epoch + 1}, step {i}")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            distributed.average_gradients(params)
            optimizer.step()
            total_steps += 1
            for key, value in scalars.items():
                sums[key] = sums.get(key, 0.0) + float(value.detach())
            bar.set_postfix(loss=f"{sums['loss'] / i:.4f}")
        bar.close()
        sums = distributed.mean_over_ranks(sums)
        steps = max(len(epoch_batches), 1)
        entry = {"epoch": epoch + 1, "steps": len(epoch_batches), "lr": float(optimizer.param_groups[0]["lr"]),
                 "seconds": time.perf_counter() - start}
        entry.update({key: value / steps for key, value in sums.items()})
        history.append(entry)
        scheduler.step()
        log.info("%s epoch %d/%d: %s", name, epoch + 1, optim.epochs,
                 ", ".join(f"{k} {v:.4g}" for k, v in entry.items() if k not in ("epoch",) and not math.isnan(v)))
        checkpoint = dict(header, state_dict=model.state_dict(), optimizer=optimizer.state_dict(),
                          scheduler=scheduler.state_dict(), loss_state=loss_module.state_dict(),
                          epoch=epoch + 1, step=total_steps, history=history, metrics={})
        checkpoint = distributed.epoch_record(checkpoint, epoch_batches)
        if distributed.is_primary():
            save_checkpoint(last_path, checkpoint)
    distributed.barrier()  # every rank returns once rank 0 has written the last epoch
    if checkpoint is None:  # every epoch was already done
        checkpoint = dict(header, state_dict=model.state_dict(), optimizer=optimizer.state_dict(),
                          scheduler=scheduler.state_dict(), loss_state=loss_module.state_dict(),
                          epoch=start_epoch, step=total_steps, history=history, metrics={})
    return TrainResult(checkpoint, history, start_epoch)


def train_config(profile: Profile, stage: str, subset: float | None,
                 extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint's train_config: the profile's shared settings, this stage's config and `extra`
    (what else a stage was trained from, such as the RPR's own frames)."""
    return (extra or {}) | {
        "profile": profile.name,
        "seed": profile.seed,
        "subset": subset,
        "image": dataclasses.asdict(profile.image),
        "eval_batch_size": profile.eval_batch_size,
        "stage": dataclasses.asdict(getattr(profile, stage)),
    }


def parent_record(run_dir: Path, *stages: str, data_dir: Path | None = None,
                  scene_list: SceneList | None = None) -> dict[str, dict[str, str]]:
    """{stage: {"file": name in run_dir, "sha256": ...}} of the finished checkpoints a stage builds on;
    with data_dir and scene_list, also CheckpointError unless they were trained on that dataset."""
    out = {}
    for stage in stages:
        path = run_dir / f"{stage}.pt"
        if not path.is_file():
            raise CheckpointError(path, f"missing: train the {stage} stage first (larpose train {stage})")
        if data_dir is not None and scene_list is not None:
            check_same_dataset(load_checkpoint(path), path, list(scene_list.names), dataset_labels_hash(data_dir))
        out[stage] = {"file": path.name, "sha256": file_sha256(path)}
    return out


def stage_header(kind: str, model_config: Any, scene_list: SceneList, data_dir: Path, config: dict[str, Any],
                 **extra: Any) -> dict[str, Any]:
    """The fixed checkpoint fields of a stage (see training.checkpoint)."""
    return dict(
        kind=kind,
        model_config=dataclasses.asdict(model_config),
        scenes=list(scene_list.names),
        dataset=dataset_info(data_dir),
        train_config=config,
        versions=versions(),
        **extra,
    )


def existing_final(run_dir: Path, name: str, overwrite: bool, config: dict[str, Any], data_dir: Path,
                   parents: tuple[str, ...] = ()) -> Path | None:
    """The finished checkpoint of `name` if it exists and may be kept (else None, after removing
    it and its resumable checkpoint when overwriting). A kept checkpoint must have been trained with
    this train config, on this dataset and from the current parent checkpoints; otherwise
    CheckpointError (retraining needs --overwrite)."""
    final, last = run_dir / f"{name}.pt", run_dir / f"{name}_last.pt"
    if overwrite:
        final.unlink(missing_ok=True)
        last.unlink(missing_ok=True)
        return None
    if not final.is_file():
        return None
    ckpt = load_checkpoint(final)
    if ckpt["train_config"] != config:
        raise CheckpointError(final, "was trained with another configuration (profile, seed, subset or stage "
                                     "settings); pass --overwrite to retrain")
    if ckpt["dataset"]["hash"] != dataset_labels_hash(data_dir):
        raise CheckpointError(final, f"was trained on another dataset than {data_dir}; pass --overwrite to retrain")
    if parents and ckpt.get("parents") != parent_record(run_dir, *parents):
        raise CheckpointError(final, f"was trained from other {'/'.join(parents)} checkpoints; "
                                     "pass --overwrite to retrain")
    log.info("%s: %s exists, skipping (pass --overwrite to retrain)", name, final)
    return final


def finish_stage(run_dir: Path, name: str, result: TrainResult, metrics: dict[str, Any], seconds: float) -> Path:
    """Write the final checkpoint (with metrics) and RUN_DIR/<name>_metrics.json; drop the
    resumable checkpoint. Returns the final checkpoint's path."""
    metrics = dict(metrics, train_history=result.history, stage_seconds=seconds)
    final = run_dir / f"{name}.pt"
    if distributed.is_primary():
        save_checkpoint(final, dict(result.checkpoint, metrics=metrics))
        atomic_write_json(run_dir / f"{name}_metrics.json", metrics)
        (run_dir / f"{name}_last.pt").unlink(missing_ok=True)
    distributed.barrier()  # the next stage's ranks read this checkpoint
    return final
