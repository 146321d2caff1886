"""Data-parallel training: two gloo ranks started by torch's elastic launcher (training.distributed).

The toy tests run training.loop.run_epochs in two ranks and check it against one process: each
rank trains on half the rows of every batch, and their averaged gradients take the steps one
process takes over the whole batches (and not those of either half alone); a resumed two-rank run
equals an uninterrupted one. Two ranks share the caches of a frozen model's outputs (backbone
maps, APR latents) block by block and each ends with what one process computes. The CLI test runs ``larpose train apr --profile smoke --nproc 2`` on
the tiny dataset and gets the one-process APR.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from larpose.errors import CheckpointError  # noqa: E402
from training import distributed  # noqa: E402
from training.checkpoint import load_checkpoint  # noqa: E402
from models.ms_transformer import MSTransformer  # noqa: E402
from training.apr_cache import apr_latents, cached_apr_latents, compute_apr_latents  # noqa: E402
from training.datasets import FrameImages, epoch_batches, load_dataset  # noqa: E402
from training.feature_cache import backbone_features, compute_features  # noqa: E402
from training.loop import run_epochs  # noqa: E402
from training.profiles import SMOKE, OptimConfig  # noqa: E402

ROWS, BATCH = 48, 4  # 12 batches an epoch, 2 rows of each per rank
EPOCHS = 3


def _toy(run_dir: Path, epochs: int, batches=None) -> dict:
    """A toy regression stage "toy" in run_dir; returns its last checkpoint dict."""
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(5, 8), nn.Tanh(), nn.Linear(8, 3))
    x = torch.randn(ROWS, 5, generator=torch.Generator().manual_seed(1))
    y = torch.sin(x[:, :3]) + x[:, 3:4]
    optim = OptimConfig(batch_size=BATCH, epochs=epochs, lr=0.05, lr_step_epochs=2, lr_gamma=0.5)

    def step(rows, epoch):
        return {"loss": ((model(x[rows]) - y[rows]) ** 2).mean()}

    header = {"kind": "pae", "model_config": {}, "scenes": ["a"], "dataset": {"dir": "d", "hash": "h"},
              "train_config": {"stage": {"optim": {"epochs": epochs}}}, "versions": {}}
    result = run_epochs(run_dir=run_dir, name="toy", header=header, model=model, loss_module=nn.Module(),
                        optim=optim, seed=3, batches=batches or (lambda e: epoch_batches(ROWS, BATCH, 3, e)),
                        step=step)
    return result.checkpoint


def _two_rank_runs(root: Path) -> None:
    """Rank work for the launcher: 3 epochs straight in root/full; 2 then 3 (resumed) in root/resumed."""
    _toy(root / "full", EPOCHS)
    _toy(root / "resumed", EPOCHS - 1)
    _toy(root / "resumed", EPOCHS)


def _first_halves(epoch: int) -> list[np.ndarray]:
    """Rank 0's share of every batch, trained alone."""
    return [rows[0::2] for rows in epoch_batches(ROWS, BATCH, 3, epoch)]


def _max_difference(a: dict, b: dict) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in a)


@pytest.fixture(scope="module")
def two_rank_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ddp")
    distributed.launch(2, _two_rank_runs, root)
    return root


def test_two_ranks_take_one_process_steps_over_the_whole_batches(two_rank_root, tmp_path):
    two = load_checkpoint(two_rank_root / "full" / "toy_last.pt", "pae")
    one = _toy(tmp_path / "one", EPOCHS)
    half = _toy(tmp_path / "half", EPOCHS, batches=_first_halves)
    assert _max_difference(two["state_dict"], one["state_dict"]) < 1e-5
    assert _max_difference(two["state_dict"], half["state_dict"]) > 1e-2
    assert two["step"] == one["step"] == EPOCHS * 12
    assert [h["loss"] for h in two["history"]] == pytest.approx([h["loss"] for h in one["history"]], rel=1e-5)
    record = two["distributed"]
    assert record["world_size"] == 2 and record["backend"] == "gloo"
    assert record["rank_rows"] == [ROWS // 2, ROWS // 2]
    assert record["rank_steps"] == [12, 12]
    assert record["rank_state_sha256"] == [distributed.state_sha256(two["state_dict"], two["loss_state"])] * 2


def test_shard_splits_every_batch_and_leaves_out_batches_smaller_than_the_ranks(monkeypatch):
    monkeypatch.setattr(distributed, "world_size", lambda: 2)
    batches = [np.array([5, 1, 7, 3]), np.array([2, 0, 6]), np.array([4])]
    monkeypatch.setattr(distributed, "rank", lambda: 0)
    first = distributed.shard(batches)
    monkeypatch.setattr(distributed, "rank", lambda: 1)
    second = distributed.shard(batches)
    assert [r.tolist() for r in first] == [[5, 7], [2, 6]]
    assert [r.tolist() for r in second] == [[1, 3], [0]]


def test_two_rank_run_resumes_as_one_uninterrupted(two_rank_root, tmp_path):
    full = load_checkpoint(two_rank_root / "full" / "toy_last.pt", "pae")
    resumed = load_checkpoint(two_rank_root / "resumed" / "toy_last.pt", "pae")
    assert resumed["epoch"] == EPOCHS and resumed["step"] == full["step"]
    for k, value in full["state_dict"].items():
        torch.testing.assert_close(resumed["state_dict"][k], value, rtol=0, atol=0)
    assert [h["loss"] for h in resumed["history"]] == [h["loss"] for h in full["history"]]
    # One process cannot resume a two-process run: its steps would differ.
    with pytest.raises(CheckpointError, match="trained with 2 process"):
        _toy(two_rank_root / "full", EPOCHS + 1)


def _smoke_apr_and_frames(data_dir: Path):
    scenes, train, _ = load_dataset(data_dir)
    torch.manual_seed(0)
    apr = MSTransformer.build(SMOKE.apr.model_config(len(scenes))).eval()
    return apr, FrameImages(data_dir, train.labels, SMOKE.image, seed=5), train


def _two_rank_caches(data_dir: Path, root: Path) -> None:
    """Rank work for the launcher: the backbone maps and APR latents of the training frames, cached in
    root, and what each rank got back in root/rank-<r>.pt."""
    apr, images, train = _smoke_apr_and_frames(data_dir)
    maps = backbone_features(root, apr, images, views=2, batch_size=3, names=("reduction_4", "reduction_3"))
    latents = apr_latents(root, "train", apr, data_dir, train, SMOKE, with_memory=True)
    torch.save({"maps": maps, "latents": {k: torch.from_numpy(v) for k, v in latents.items()}},
               root / f"rank-{distributed.rank()}.pt")


def test_two_ranks_share_the_cached_outputs_of_a_frozen_model(tiny_dataset, tmp_path):
    apr, images, train = _smoke_apr_and_frames(tiny_dataset)
    torch.save(apr.state_dict(), tmp_path / "apr.pt")  # what the latents' cache key names
    distributed.launch(2, _two_rank_caches, tiny_dataset, tmp_path)
    with torch.no_grad():
        maps = compute_features(apr, images, 2, 3, ("reduction_4", "reduction_3"))
    latents = compute_apr_latents(apr, FrameImages(tiny_dataset, train.labels, SMOKE.image), train, 3,
                                  with_memory=True)
    written = torch.load(tmp_path / "cache" / "backbone_train.pt", weights_only=True)["maps"]
    for got in [written] + [torch.load(tmp_path / f"rank-{r}.pt", weights_only=True)["maps"] for r in (0, 1)]:
        assert set(got) == set(maps)
        for name, value in maps.items():
            assert got[name].shape == value.shape == (2, len(train), *value.shape[2:])
            torch.testing.assert_close(got[name].float(), value.float(), atol=2e-3, rtol=1e-3)
    cached = cached_apr_latents(tmp_path, "train", train, SMOKE.image, with_memory=True)
    for got in [cached] + [{k: v.numpy() for k, v in torch.load(tmp_path / f"rank-{r}.pt", weights_only=True)
                            ["latents"].items()} for r in (0, 1)]:
        assert set(got) == set(latents)
        for name, value in latents.items():
            np.testing.assert_allclose(got[name].astype(np.float64), value.astype(np.float64), atol=2e-3, rtol=1e-3)
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["apr_latents_train.pt", "backbone_train.pt"]


def test_train_apr_smoke_with_two_processes(tiny_dataset, smoke_run, tmp_path):
    from training.checkpoint import load_model

    run_dir = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "larpose.cli", "train", "apr", "--profile", "smoke", "--data", str(tiny_dataset),
         "--out", str(run_dir), "--nproc", "2", "--threads", "1"],
        capture_output=True, text=True, timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines() == [str(run_dir / "apr.pt")]  # printed once, by rank 0
    two = load_checkpoint(run_dir / "apr.pt", "apr")
    one = load_checkpoint(smoke_run / "apr.pt", "apr")
    record = two["distributed"]
    assert record["world_size"] == 2
    assert record["rank_state_sha256"] == [distributed.state_sha256(two["state_dict"], two["loss_state"])] * 2
    assert record["rank_steps"] == [h["steps"] for h in one["history"]][-1:] * 2
    assert [h["steps"] for h in two["history"]] == [h["steps"] for h in one["history"]] == [6] * len(one["history"])
    # Loads as a one-process checkpoint does, and is the one-process APR: the smoke APR draws no dropout.
    assert set(two) == set(one) | {"distributed"}
    load_model(run_dir / "apr.pt", "apr")
    assert _max_difference(two["state_dict"], one["state_dict"]) < 1e-3
    # Absolute as well as relative: the learned loss weights take the loss near zero (0.13 by the third epoch),
    # where the ranks' other summation order (1.6e-5 on one CPU) exceeds a purely relative 1e-4.
    assert [h["loss"] for h in two["history"]] == pytest.approx([h["loss"] for h in one["history"]], rel=1e-4,
                                                                abs=1e-4)
    assert two["metrics"]["test"] and (run_dir / "apr_metrics.json").is_file()
    assert sorted(p.name for p in run_dir.iterdir()) == ["apr.pt", "apr_metrics.json", "cache"]
