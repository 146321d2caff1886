"""``larpose eval`` and ``larpose reproduce`` (torch-free until a handler runs).

- ``eval RUN_DIR --data DIR``: per-frame CSV and summary JSON of a trained run (training.evaluate_run).
- ``reproduce --data DIR --out OUT``: the paper's tables and figure from the project's own runs
  (training.reproduce), resumable; ``--report-only`` rewrites the report from existing results
  without torch (larpose.report).
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from larpose.argtypes import integer_at_least, unit_interval
from larpose.errors import MissingExtraError
from training.names import PROFILE_NAMES, SELECTIONS, TRANSLATION_GAIN_HELP


def register(subparsers: argparse._SubParsersAction) -> None:
    evaluate = subparsers.add_parser(
        "eval",
        help="score a trained run on a split: APR, refinements, nearest-training-pose start",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Writes RUN_DIR/eval/<split>_frames.csv and <split>_summary.json (with --frames-from DIR: "
                    "RUN_DIR/eval-<DIR's name>/; or into --out).",
    )
    evaluate.add_argument("run_dir", type=Path, help="training run folder (apr.pt, pae.pt, rpr.pt)")
    evaluate.add_argument("--data", type=Path, required=True, help="dataset folder the run was trained on")
    evaluate.add_argument("--iterations", type=integer_at_least(0), default=3,
                          help="refinement iterations (0: APR alone)")
    evaluate.add_argument("--split", choices=("test", "val", "train"), default="test", help="frames to localize")
    evaluate.add_argument("--frames-from", type=Path, default=None, metavar="DIR",
                          help="take the split's frames from DIR instead (e.g. a held-out --splits test --seed N "
                               "render of the same scenes); --data still names the training data")
    evaluate.add_argument("--out", type=Path, default=None,
                          help="output folder (default RUN_DIR/eval; with --frames-from, RUN_DIR/eval-<its folder name>)")
    evaluate.add_argument("--threads", type=integer_at_least(1), default=None,
                          help="torch CPU threads (default: torch's)")
    evaluate.add_argument("--batch-size", type=integer_at_least(1), default=None,
                          help="inference batch (default: the run's eval_batch_size)")
    evaluate.add_argument("--translation-gain", type=unit_interval, default=1.0, help=TRANSLATION_GAIN_HELP)
    evaluate.set_defaults(handler=_eval)

    reproduce = subparsers.add_parser(
        "reproduce",
        help="run the paper's experiments and write OUT/paper-reproduction.md with figures",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Resumable: each experiment's run lives in OUT/runs/<name>/ and is skipped once its "
                    "results.json exists.",
    )
    reproduce.add_argument("--data", type=Path, required=True, help="rendered benchmark (indexed)")
    reproduce.add_argument("--out", type=Path, required=True, help="report folder (runs go to OUT/runs/)")
    reproduce.add_argument("--only", action="append", choices=SELECTIONS, default=None,
                           help="run only this part (repeatable); the report shows every finished part")
    reproduce.add_argument("--run", action="append", dest="runs", metavar="NAME", default=None,
                           help="only this experiment of the selection, e.g. frac30-s1 (repeatable)")
    reproduce.add_argument("--profile", choices=PROFILE_NAMES, default="cpu", help="training recipe")
    reproduce.add_argument("--seeds", type=integer_at_least(1), default=1, help="seeds per Table 2 fraction")
    reproduce.add_argument("--iterations", type=integer_at_least(1), default=3, help="refinement iterations evaluated")
    reproduce.add_argument("--bundle", type=Path, default=None,
                           help="exported bundle of OUT/runs/frac100-s0 for the ONNX figures "
                                "(default: export one into OUT/bundle)")
    reproduce.add_argument("--overwrite", action="store_true", help="redo the selected experiments")
    reproduce.add_argument("--report-only", action="store_true", help="only rewrite the report from OUT's results")
    reproduce.set_defaults(handler=_reproduce)


def _require_torch() -> None:
    if importlib.util.find_spec("torch") is None:
        raise MissingExtraError("train", "torch")


def _eval(args: argparse.Namespace) -> int:
    _require_torch()
    from training.evaluate_run import main

    print(main(args.run_dir, args.data, iterations=args.iterations, split=args.split, out=args.out,
               threads=args.threads, batch_size=args.batch_size, frames_from=args.frames_from,
               translation_gain=args.translation_gain))
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("matplotlib") is None:
        raise MissingExtraError("synth", "matplotlib")
    if args.report_only:
        from larpose.report.reproduction import write_report

        print(write_report(args.out))
        return 0
    _require_torch()
    from training.reproduce import main

    print(main(args.data, args.out, profile=args.profile, only=args.only, seeds=args.seeds,
               iterations=args.iterations, overwrite=args.overwrite, bundle=args.bundle, runs=args.runs))
    return 0
