"""``larpose train apr|pae|rpr|baselines|all``: the training steps (torch-free until a handler runs).

``all`` runs apr -> pae -> rpr; a stage whose final checkpoint exists is skipped (``--overwrite``
retrains), and an interrupted stage resumes from its last completed epoch.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
from pathlib import Path

from larpose.errors import MissingExtraError
from training.names import PROFILE_NAMES

STAGES = ("apr", "pae", "rpr", "baselines")
CHAIN = ("apr", "pae", "rpr")


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1], got {text!r}") from None
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"expected a fraction in (0, 1], got {text!r}")
    return value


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
    train.add_argument("--subset", type=_fraction, default=None,
                       help="train on this fraction of each scene's training frames (e.g. 0.3)")
    train.add_argument("--seed", type=int, default=0, help="seed of the subset, the pairs and training")
    train.add_argument("--threads", type=int, default=None,
                       help="torch CPU threads (default: the profile's num_threads)")
    train.add_argument("--overwrite", action="store_true", help="retrain stages whose checkpoints exist")
    train.set_defaults(handler=_train)


def _train(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("torch") is None:
        raise MissingExtraError("train", "torch")
    from training.profiles import get_profile

    overrides = {"seed": args.seed} if args.threads is None else {"seed": args.seed, "num_threads": args.threads}
    profile = get_profile(args.profile, **overrides)
    stages = CHAIN if args.stage == "all" else (args.stage,)
    for stage in stages:
        module = importlib.import_module(f"training.train_{stage}")
        out = module.main(profile, args.data, args.out, subset=args.subset, overwrite=args.overwrite)
        print(out)
    return 0
