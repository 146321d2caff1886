"""Training checkpoints: one dict per file, written atomically, read with ``weights_only=True``.

Contract (notes/contracts.md): ``{"kind", "model_config", "state_dict", "optimizer", "epoch", "step",
"scenes", "dataset": {"dir", "hash"}, "train_config", "versions", "metrics"}``; stages may add keys
(``scheduler``, ``loss_state``, ``components`` ...). Only tensors and plain Python values are stored,
so ``torch.load(path, weights_only=True)`` can read every checkpoint larpose writes.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch
from torch import nn

import models

from larpose.errors import CheckpointError
from larpose.fsio import atomic_write_bytes
from larpose.provenance import dataset_labels_hash, package_versions

KINDS = ("apr", "pae", "pae_rpr", "image_rpr", "concat_pae_rpr")
REQUIRED_KEYS = (
    "kind", "model_config", "state_dict", "optimizer", "epoch", "step", "scenes", "dataset",
    "train_config", "versions", "metrics",
)


CHECKPOINT_PACKAGES = ("larpose", "python", "torch", "numpy")
"""The versions a checkpoint records."""


def versions() -> dict[str, str]:
    return package_versions(CHECKPOINT_PACKAGES)


def dataset_info(data_dir: str | Path) -> dict[str, str]:
    return {"dir": str(Path(data_dir).resolve()), "hash": dataset_labels_hash(data_dir)}


def save_tensors(path: str | Path, obj: Any) -> Path:
    """torch.save `obj` (tensors and plain Python values) to memory, then write it to `path` atomically."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    return atomic_write_bytes(path, buffer.getvalue())


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> Path:
    """Validate the contract keys, torch.save to memory, check that ``weights_only`` loading reads
    it back (only tensors and plain Python values inside), then write atomically."""
    missing = [k for k in REQUIRED_KEYS if k not in checkpoint]
    if missing:
        raise ValueError(f"checkpoint for {path} lacks {missing}")
    if checkpoint["kind"] not in KINDS:
        raise ValueError(f"unknown checkpoint kind {checkpoint['kind']!r}; expected one of {KINDS}")
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    buffer.seek(0)
    try:
        torch.load(buffer, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"checkpoint for {path} holds objects weights_only loading rejects: {exc}") from exc
    return atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Read a checkpoint (CPU tensors); CheckpointError if missing, unreadable, of another kind or
    lacking contract keys."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(path, "no such checkpoint")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for truncated or foreign files
        raise CheckpointError(path, f"cannot be read as a checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(checkpoint, dict):
        raise CheckpointError(path, f"holds a {type(checkpoint).__name__}, expected a dict")
    missing = [k for k in REQUIRED_KEYS if k not in checkpoint]
    if missing:
        raise CheckpointError(path, f"lacks the keys {missing}")
    if kind is not None and checkpoint["kind"] != kind:
        raise CheckpointError(path, f"is a {checkpoint['kind']!r} checkpoint, expected {kind!r}")
    return checkpoint


def check_same_dataset(checkpoint: dict[str, Any], path: str | Path, scenes: list[str], data_hash: str) -> None:
    """CheckpointError unless the checkpoint was trained on these scenes (same order) and dataset."""
    if list(checkpoint["scenes"]) != list(scenes):
        raise CheckpointError(path, f"was trained on scenes {checkpoint['scenes']}, this dataset has {scenes}")
    if checkpoint["dataset"]["hash"] != data_hash:
        raise CheckpointError(path, "was trained on a different dataset (labels hash differs); pass --overwrite to retrain")


def load_model(path: str | Path, kind: str) -> nn.Module:
    """The model of the `kind` checkpoint at `path`, in eval mode (``models.load``)."""
    return models.load(load_checkpoint(path, kind))
