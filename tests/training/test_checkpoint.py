import os
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from larpose.errors import CheckpointError  # noqa: E402
from larpose.provenance import dataset_labels_hash  # noqa: E402
from training.checkpoint import (  # noqa: E402
    REQUIRED_KEYS,
    check_same_dataset,
    load_checkpoint,
    save_checkpoint,
)


def _checkpoint(**overrides):
    ckpt = {
        "kind": "pae",
        "model_config": {"num_scenes": 2, "d_model": 8, "hidden_dims": (4, 4)},
        "state_dict": {"w": torch.arange(6.0).reshape(2, 3)},
        "optimizer": {"state": {}, "param_groups": [{"lr": 1e-4}]},
        "epoch": 3,
        "step": 30,
        "scenes": ["aisle", "shelf"],
        "dataset": {"dir": "/data", "hash": "ab" * 32},
        "train_config": {"profile": "smoke", "subset": None, "stage": {"optim": {"epochs": 3}}},
        "versions": {"torch": str(torch.__version__)},
        "metrics": {"test": {"apr": {"mean_of_medians": {"position_m": 0.5}}}},
    }
    ckpt.update(overrides)
    return ckpt


def test_round_trip_with_weights_only(tmp_path):
    path = save_checkpoint(tmp_path / "run" / "pae.pt", _checkpoint())
    raw = torch.load(path, weights_only=True)
    back = load_checkpoint(path, "pae")
    for ckpt in (raw, back):
        assert torch.equal(ckpt["state_dict"]["w"], torch.arange(6.0).reshape(2, 3))
        assert {k: v for k, v in ckpt.items() if k != "state_dict"} == {
            k: v for k, v in _checkpoint().items() if k != "state_dict"}
    assert set(REQUIRED_KEYS) <= set(back)


def test_rejects_objects_weights_only_cannot_read_and_keeps_the_old_file(tmp_path):
    path = save_checkpoint(tmp_path / "pae.pt", _checkpoint())
    before = path.read_bytes()
    with pytest.raises(ValueError, match="weights_only"):
        save_checkpoint(path, _checkpoint(metrics={"path": Path("/x")}))
    assert path.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["pae.pt"]  # no temporary file left behind


def test_rejects_missing_keys_and_unknown_kind(tmp_path):
    broken = _checkpoint()
    del broken["scenes"]
    with pytest.raises(ValueError, match="scenes"):
        save_checkpoint(tmp_path / "a.pt", broken)
    with pytest.raises(ValueError, match="unknown checkpoint kind"):
        save_checkpoint(tmp_path / "a.pt", _checkpoint(kind="resnet"))
    assert not (tmp_path / "a.pt").exists()


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(CheckpointError, match="missing.pt: no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    path = save_checkpoint(tmp_path / "pae.pt", _checkpoint())
    with pytest.raises(CheckpointError, match="pae.pt: is a 'pae' checkpoint, expected 'apr'"):
        load_checkpoint(path, "apr")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="truncated.pt: cannot be read"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(1)}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt: lacks the keys"):
        load_checkpoint(foreign)


def test_dataset_labels_hash_follows_the_labels(tmp_path):
    (tmp_path / "labels").mkdir()
    (tmp_path / "scenes.json").write_text('{"scenes": ["a"]}')
    (tmp_path / "labels" / "train.csv").write_text("x\n")
    first = dataset_labels_hash(tmp_path)
    assert dataset_labels_hash(tmp_path) == first and len(first) == 64
    (tmp_path / "labels" / "train.csv").write_text("y\n")
    second = dataset_labels_hash(tmp_path)
    assert second != first
    ckpt = _checkpoint(dataset={"dir": str(tmp_path), "hash": second})
    check_same_dataset(ckpt, "c.pt", ["aisle", "shelf"], second)
    with pytest.raises(CheckpointError, match="scenes"):
        check_same_dataset(ckpt, "c.pt", ["shelf", "aisle"], second)
    with pytest.raises(CheckpointError, match="different dataset"):
        check_same_dataset(ckpt, "c.pt", ["aisle", "shelf"], first)
