"""Data-parallel training with torch.distributed: the same stages in N processes.

- Launch: ``larpose train STAGE --nproc N`` starts N processes on this machine with torch's
  elastic launcher (``elastic_launch``, what ``torchrun --standalone`` runs); ``torchrun
  --nproc-per-node N -m larpose.cli train STAGE ...`` (any torchrun form, several nodes too) runs
  the same code, each process finding its rank in torchrun's environment.
- Process group: gloo for CPU tensors, and nccl for CUDA tensors where a GPU is present
  (``cpu:gloo,cuda:nccl``); the stages train on the CPU today, so gloo carries the gradients.
- Sampler: every rank builds the same seeded batch list of an epoch (a stage's ``batches(epoch)``,
  row indices) and trains on every N-th row of each batch from its rank on. Every rank takes every
  step, so N processes run the recipe of one: the same batches, steps and schedule, each step's
  arithmetic split N ways.
- Gradients: averaged over the ranks after every backward pass (one all-reduce of all of them); with
  equal shares that is the gradient of the whole batch's mean loss.
- Writes and logs: rank 0 alone writes checkpoints, caches and metrics, logs at INFO and draws
  progress bars; other ranks log warnings only. A cache of a model's outputs over frames is computed
  in contiguous blocks of frames, one a rank, which all ranks then read (``map_rows``); other caches
  are built by rank 0 while the others wait (``rank_zero_first``). After every epoch the ranks
  compare a sha256 of their weights; a difference stops the run.

Resuming needs the same process count: a run's checkpoints record it (``distributed`` key), and
a resumed run computes what an uninterrupted one with that count would (each rank seeds its own
dropout, so another count would draw other masks).
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import logging
import os
import shutil
import sys
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
import torch.distributed as dist

from larpose.errors import CheckpointError, DistributedError, LarposeError
from training.checkpoint import save_tensors

log = logging.getLogger(__name__)
T = TypeVar("T")

COLLECTIVE_TIMEOUT = datetime.timedelta(hours=2)
"""How long a rank waits in a collective: long enough for rank 0 to build the CamNet pairs, or for the
slowest rank to finish its block of a shared pass (map_rows), while the others wait at the barrier."""


def rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def world_size() -> int:
    return dist.get_world_size() if dist.is_initialized() else 1


def is_primary() -> bool:
    """Whether this process writes and logs: rank 0, or the only process."""
    return rank() == 0


def launched() -> bool:
    """Whether torchrun (or elastic_launch) started this process as one rank of a group."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1 and "RANK" in os.environ


def backend() -> str:
    return "cpu:gloo,cuda:nccl" if torch.cuda.is_available() else "gloo"


@contextlib.contextmanager
def process_group() -> Iterator[None]:
    """Join the process group torchrun's environment describes, for the duration; outside such a
    launch (or inside a group already joined) nothing happens. Ranks other than 0 log warnings only."""
    if not launched() or dist.is_initialized():
        yield
        return
    if torch.cuda.is_available():
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        if local_rank < torch.cuda.device_count():
            torch.cuda.set_device(local_rank)
    dist.init_process_group(backend=backend(), timeout=COLLECTIVE_TIMEOUT)
    if not is_primary():
        logging.getLogger().setLevel(logging.WARNING)
    log.info("process group: %d ranks over %s", world_size(), backend())
    try:
        yield
    finally:
        dist.destroy_process_group()


def _worker(verbose: bool, fn: Callable[..., T], *args: Any) -> T:
    """One rank started by `launch`: the CLI's logging, the process group, then fn(*args); a
    LarposeError ends the rank with one line naming it, as the CLI does, and exit status 1."""
    from larpose.cli import configure_logging

    configure_logging(verbose)
    try:
        with process_group():
            return fn(*args)
    except LarposeError as exc:
        print(f"larpose: error: rank {os.environ.get('RANK', '0')}: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


def launch(nproc: int, fn: Callable[..., T], *args: Any, verbose: bool = False) -> T:
    """Run fn(*args) in `nproc` processes on this machine, as ``torchrun --standalone
    --nproc-per-node nproc`` would (a local c10d rendezvous, no restarts); returns rank 0's result.

    fn and args must be picklable (the ranks are spawned). DistributedError if a rank fails.
    """
    from torch.distributed.elastic.multiprocessing import DefaultLogsSpecs
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    config = LaunchConfig(
        min_nodes=1, max_nodes=1, nproc_per_node=nproc, run_id=str(uuid.uuid4()), rdzv_backend="c10d",
        rdzv_endpoint="localhost:0", max_restarts=0, start_method="spawn",
        logs_specs=DefaultLogsSpecs(log_dir=os.devnull),  # the ranks print to this console; no log files
    )
    try:
        results = elastic_launch(config, _worker)(verbose, fn, *args)
    except ChildFailedError as exc:
        failed = ", ".join(f"rank {r} (exit {f.exitcode})" for r, f in sorted(exc.failures.items()))
        raise DistributedError(f"{failed} of {nproc} training processes failed; see its output above") from None
    return results[0]


def shard(batches: Sequence[np.ndarray]) -> list[np.ndarray]:
    """This rank's share of every batch of an epoch (each batch the row indices of its samples):
    every world_size-th row from its rank on. Every rank takes every step, so an epoch has the
    steps, batches and learning-rate schedule of one process; a batch with fewer rows than ranks
    is left out (no rank may take an empty step)."""
    world = world_size()
    if world == 1:
        return list(batches)
    return [np.asarray(rows)[rank()::world] for rows in batches if len(rows) >= world]


def rank_seed(seed: int) -> int:
    """`seed` for rank 0 (so one process seeds as before), a seed derived from it for the others."""
    if rank() == 0:
        return seed
    return int(np.random.SeedSequence([seed, rank()]).generate_state(1, dtype=np.uint64)[0])


def average_gradients(params: Sequence[torch.nn.Parameter]) -> None:
    """Replace every gradient by its mean over the ranks, in one all-reduce; a parameter no rank
    gave a gradient keeps None, one only some ranks did counts zero on the others."""
    if world_size() == 1 or not params:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    present = torch.tensor([p.grad is not None for p in params], dtype=grads[0].dtype, device=grads[0].device)
    flat = torch.cat([g.reshape(-1) for g in grads] + [present])
    dist.all_reduce(flat)
    offset = 0
    for i, (p, g) in enumerate(zip(params, grads, strict=True)):
        n = g.numel()
        has_grad = bool(flat[flat.numel() - len(params) + i] > 0)
        p.grad = (flat[offset:offset + n].view_as(p) / world_size()) if has_grad else None
        offset += n


def mean_over_ranks(sums: dict[str, float]) -> dict[str, float]:
    """Each value averaged over the ranks (every rank has the same keys)."""
    if world_size() == 1 or not sums:
        return sums
    keys = sorted(sums)
    values = torch.tensor([sums[k] for k in keys], dtype=torch.float64)
    dist.all_reduce(values)
    return {k: float(v) / world_size() for k, v in zip(keys, values.tolist(), strict=True)}


def state_sha256(*state_dicts: dict[str, torch.Tensor]) -> str:
    """sha256 over the names and bytes of every tensor of the state dicts, in order."""
    digest = hashlib.sha256()
    for state in state_dicts:
        for name, tensor in sorted(state.items()):
            digest.update(name.encode() + tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def gather(value: T) -> list[T]:
    """[value of rank 0, value of rank 1, ...] on every rank (picklable values)."""
    if world_size() == 1:
        return [value]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, value)
    return out


def header_record() -> dict[str, Any]:
    """The checkpoint header's ``distributed`` entry, {} in one process: {"world_size", "backend"}."""
    return {} if world_size() == 1 else {"distributed": {"world_size": world_size(), "backend": backend()}}


def epoch_record(checkpoint: dict[str, Any], batches: Sequence[np.ndarray]) -> dict[str, Any]:
    """`checkpoint` with this epoch's record of every rank in ``distributed`` (several processes):
    ``rank_rows`` (how many samples each rank trained on, its `batches`), ``rank_steps`` and
    ``rank_state_sha256`` (state_sha256 of model and loss state); DistributedError if the ranks'
    weights differ."""
    if world_size() == 1:
        return checkpoint
    own = {"rows": int(sum(len(rows) for rows in batches)), "steps": len(batches),
           "sha256": state_sha256(checkpoint["state_dict"], checkpoint["loss_state"])}
    ranks = gather(own)
    digests = [r["sha256"] for r in ranks]
    if len(set(digests)) != 1:
        raise DistributedError(f"epoch {checkpoint['epoch']}: the ranks' weights differ ({digests})")
    record = dict(checkpoint["distributed"], rank_rows=[r["rows"] for r in ranks],
                  rank_steps=[r["steps"] for r in ranks], rank_state_sha256=digests)
    return dict(checkpoint, distributed=record)


def check_resumable(checkpoint: dict[str, Any], path: os.PathLike) -> None:
    """CheckpointError unless `checkpoint` was trained with this run's process count."""
    trained_with = checkpoint.get("distributed", {}).get("world_size", 1)
    if trained_with != world_size():
        raise CheckpointError(path, f"holds a run trained with {trained_with} process(es), this one has "
                                    f"{world_size()}; resume with --nproc {trained_with}, or pass --overwrite")


def barrier() -> None:
    if world_size() > 1:
        dist.barrier()


@contextlib.contextmanager
def rank_zero_first() -> Iterator[None]:
    """Rank 0 runs the block first (computing and writing a cache), then the others run it (reading
    the cache rank 0 wrote). Every rank must enter it."""
    if not is_primary():
        barrier()
    yield
    if is_primary():  # not reached when the block raised: the launcher then stops the other ranks
        barrier()


def map_rows(n: int, compute: Callable[[np.ndarray], dict[str, torch.Tensor]], scratch: Path,
             axis: int = 0) -> dict[str, torch.Tensor]:
    """compute(rows) over rows 0..n-1 split in contiguous blocks, one a rank, each output
    concatenated over the blocks along `axis`, on every rank: the result of compute(arange(n)).

    The blocks travel through files in `scratch` (a gloo all-gather would hold a second copy of
    every block in memory), removed once every rank has read them. Every rank must call it."""
    world = world_size()
    if world == 1 or n < world:
        return compute(np.arange(n))
    bounds = np.linspace(0, n, world + 1).round().astype(int)
    own = compute(np.arange(bounds[rank()], bounds[rank() + 1]))
    scratch = Path(scratch)
    save_tensors(scratch / f"rank-{rank()}.pt", own)
    barrier()
    blocks = [own if r == rank() else torch.load(scratch / f"rank-{r}.pt", map_location="cpu", weights_only=True)
              for r in range(world)]
    barrier()
    if is_primary():
        shutil.rmtree(scratch, ignore_errors=True)
    return {name: torch.cat([block[name] for block in blocks], dim=axis) for name in own}
