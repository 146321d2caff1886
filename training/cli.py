"""``larpose train apr|pae|rpr|baselines|all``: the training steps (torch-free until a handler runs).

``all`` runs apr -> pae -> rpr; a stage whose final checkpoint exists is skipped (``--overwrite``
retrains), and an interrupted stage resumes from its last completed epoch. ``--nproc N`` trains
data-parallel in N processes (training.distributed; ``torchrun --nproc-per-node N -m larpose.cli
train ...`` is the same). ``--set FIELD=VALUE`` changes one field of the profile (dotted, e.g.
``--set rpr.optim.epochs=12 --set rpr.model.translation_residual=True``); the checkpoint records the
profile it trained with.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
from pathlib import Path

from larpose.argtypes import fraction, integer_at_least
from larpose.errors import MissingExtraError, UsageError
from training.names import PROFILE_NAMES

STAGES = ("apr", "pae", "rpr", "baselines")
CHAIN = ("apr", "pae", "rpr")


def _override(text: str) -> tuple[str, object]:
    """"FIELD=VALUE" -> (FIELD, VALUE as a Python literal, or the text itself: ``rpr.pairs=both``)."""
    path, sep, value = text.partition("=")
    if not sep or not path:
        raise argparse.ArgumentTypeError(f"expected FIELD=VALUE, got {text!r}")
    try:
        return path, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return path, value


def register(subparsers: argparse._SubParsersAction) -> None:
    train = subparsers.add_parser(
        "train",
        help="train the APR, PAE, PAE-based RPR and baselines",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description=__doc__,
    )
    train.add_argument("stage", choices=STAGES + ("all",), help="what to train ('all' = apr, pae, rpr)")
    train.add_argument("--data", type=Path, required=True, help="dataset folder (7Scenes layout, indexed)")
    train.add_argument("--profile", choices=PROFILE_NAMES, default="cpu", help="training recipe")
    train.add_argument("--out", type=Path, required=True, help="run folder for checkpoints, caches and metrics")
    train.add_argument("--subset", type=fraction, default=None,
                       help="train on this fraction of each scene's training frames (e.g. 0.3)")
    train.add_argument("--seed", type=int, default=0, help="seed of the subset, the pairs and training")
    train.add_argument("--threads", type=int, default=None,
                       help="torch CPU threads (default: the profile's num_threads)")
    train.add_argument("--overwrite", action="store_true", help="retrain stages whose checkpoints exist")
    train.add_argument("--nproc", type=integer_at_least(1), default=1,
                       help="data-parallel processes on this machine (torch.distributed, started by torch's "
                            "elastic launcher; each uses --threads torch threads)")
    train.add_argument("--rpr-data", type=Path, default=None,
                       help="dataset of the same scenes whose training frames the RPR trains on instead of the "
                            "APR's (walks the APR never saw: their latents carry the errors of new images)")
    train.add_argument("--set", dest="overrides", type=_override, action="append", default=[],
                       metavar="FIELD=VALUE", help="set a profile field, dotted (repeatable), e.g. rpr.optim.epochs=12")
    train.set_defaults(handler=_train)


def _train(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("torch") is None:
        raise MissingExtraError("train", "torch")
    from training import distributed
    from training.profiles import get_profile, replace_path

    overrides = {"seed": args.seed} if args.threads is None else {"seed": args.seed, "num_threads": args.threads}
    profile = get_profile(args.profile, **overrides)
    for path, value in args.overrides:
        try:
            profile = replace_path(profile, path, value)
        except (AttributeError, TypeError, ValueError) as exc:
            raise UsageError(f"--set {path}={value!r}: {exc}") from None

    stages = CHAIN if args.stage == "all" else (args.stage,)
    run = (stages, profile, args.data, args.out, args.subset, args.overwrite, args.rpr_data)
    if args.nproc > 1 and not distributed.launched():
        distributed.launch(args.nproc, _run_stages, *run, verbose=args.verbose)
    else:  # one process, or one rank that torchrun started
        with distributed.process_group():
            _run_stages(*run)
    return 0


def _run_stages(stages: tuple[str, ...], profile, data_dir: Path, run_dir: Path, subset: float | None,
                overwrite: bool, rpr_data: Path | None) -> None:
    """Train `stages` in order; rank 0 (or the only process) prints each final checkpoint's path."""
    from training import distributed

    for stage in stages:
        module = importlib.import_module(f"training.train_{stage}")
        extra = {"rpr_data": rpr_data} if stage == "rpr" else {}
        out = module.main(profile, data_dir, run_dir, subset=subset, overwrite=overwrite, **extra)
        if distributed.is_primary():
            print(out, flush=True)
