import pytest

torch = pytest.importorskip("torch")

from torch import nn  # noqa: E402

from larpose.errors import CheckpointError  # noqa: E402
from training.checkpoint import load_checkpoint  # noqa: E402
from training.datasets import epoch_batches  # noqa: E402
from training.loop import frozen, run_epochs  # noqa: E402
from training.profiles import OptimConfig  # noqa: E402


class Scale(nn.Module):
    def __init__(self):
        super().__init__()
        self.log_s = nn.Parameter(torch.zeros(()))


def _train(run_dir, epochs, interrupt_at_epoch=None, lr=1e-2, freeze_first=False):
    """A toy stage "toy" in run_dir (its epochs in run_dir/toy_last.pt)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 16), nn.Dropout(0.2), nn.Linear(16, 1))
    if freeze_first:
        frozen(model[0])
    scale = Scale()
    x = torch.randn(40, 3, generator=torch.Generator().manual_seed(1))
    y = x.sum(1, keepdim=True)
    optim = OptimConfig(batch_size=8, epochs=epochs, lr=lr, lr_step_epochs=2, lr_gamma=0.5)

    def step(rows, epoch):
        if epoch == interrupt_at_epoch:
            raise KeyboardInterrupt
        loss = ((model(x[rows]) - y[rows]) ** 2).mean() * torch.exp(-scale.log_s) + scale.log_s
        return {"loss": loss}

    header = {"kind": "pae", "model_config": {}, "scenes": ["a"], "dataset": {"dir": "d", "hash": "h"},
              "train_config": {"stage": {"optim": {"epochs": epochs, "lr": lr}}}, "versions": {}}
    result = run_epochs(run_dir=run_dir, name="toy", header=header, model=model, loss_module=scale, optim=optim, seed=3, batches=lambda e: epoch_batches(40, 8, 3, e), step=step)
    return model, result


def test_resume_continues_at_the_next_epoch_and_matches_an_uninterrupted_run(tmp_path):
    reference, full = _train(tmp_path / "full", epochs=4)
    assert [h["epoch"] for h in full.history] == [1, 2, 3, 4]
    assert full.history[-1]["loss"] < full.history[0]["loss"]
    assert [h["lr"] for h in full.history] == [1e-2, 1e-2, 5e-3, 5e-3]

    with pytest.raises(KeyboardInterrupt):
        _train(tmp_path, epochs=4, interrupt_at_epoch=2)
    saved = load_checkpoint(tmp_path / "toy_last.pt", "pae")
    assert saved["epoch"] == 2 and saved["step"] == 10 and len(saved["history"]) == 2

    resumed, result = _train(tmp_path, epochs=4)
    assert result.resumed_from_epoch == 2
    assert [h["epoch"] for h in result.history] == [1, 2, 3, 4]
    assert result.checkpoint["epoch"] == 4 and result.checkpoint["step"] == 20
    for a, b in zip(reference.state_dict().values(), resumed.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert [h["loss"] for h in result.history] == pytest.approx([h["loss"] for h in full.history])


def test_resume_allows_more_epochs_but_not_another_config(tmp_path):
    _train(tmp_path, epochs=2)
    _, more = _train(tmp_path, epochs=3)
    assert more.resumed_from_epoch == 2 and len(more.history) == 3
    with pytest.raises(CheckpointError, match="another configuration"):
        _train(tmp_path, epochs=4, lr=5e-3)


def test_frozen_parameters_are_not_trained(tmp_path):
    torch.manual_seed(0)
    initial = nn.Sequential(nn.Linear(3, 16), nn.Dropout(0.2), nn.Linear(16, 1)).state_dict()
    model, result = _train(tmp_path, epochs=2, freeze_first=True)
    torch.testing.assert_close(model[0].weight, initial["0.weight"], rtol=0, atol=0)
    assert not torch.equal(model[2].weight, initial["2.weight"])
    assert len(result.checkpoint["optimizer"]["param_groups"][0]["params"]) == 3  # layer 2's two tensors + scale
