"""`larpose export RUN_DIR --out BUNDLE_DIR`: turn a trained run into an ONNX model bundle.

Torch-free at import time: the handler imports the exporter (and torch) only when it runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path

from larpose.argtypes import integer_at_least, unit_interval
from larpose.errors import MissingExtraError
from training.names import TRANSLATION_GAIN_HELP


def register(subparsers: argparse._SubParsersAction) -> None:
    export = subparsers.add_parser(
        "export",
        help="export a trained run to an ONNX model bundle (apr, image_encoder, refine_step, refine_unrolled)",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    export.add_argument("run_dir", type=Path, help="training run folder with the stages' checkpoints")
    export.add_argument("--out", type=Path, required=True, help="bundle folder to write")
    export.add_argument("--quantize", choices=("int8",), default=None,
                        help="dynamic int8 quantization of the weights (onnxruntime.quantization)")
    export.add_argument("--iterations", type=integer_at_least(1), default=3,
                        help="default number of refinement iterations recorded in the manifest")
    export.add_argument("--max-iterations", type=integer_at_least(1), default=10,
                        help="most refinement iterations a request may ask for")
    export.add_argument("--unroll", type=integer_at_least(2), default=3,
                        help="refine steps of refine_unrolled.onnx, the graph that runs them in one call (the "
                             "service runs N steps per call while N remain, the rest through refine_step)")
    export.add_argument("--translation-gain", type=unit_interval, default=1.0, help=TRANSLATION_GAIN_HELP)
    export.add_argument("--samples-per-scene", type=integer_at_least(1), default=1,
                        help="test-split images copied into the bundle per scene")
    export.add_argument("--data", type=Path, default=None,
                        help="dataset the run was trained on (when unset: the folder its checkpoints record)")
    export.add_argument("--overwrite", action="store_true", help="replace an existing bundle")
    export.set_defaults(handler=_export)


def _export(args: argparse.Namespace) -> int:
    if args.iterations > args.max_iterations:
        print(f"larpose export: error: --iterations {args.iterations} exceeds --max-iterations "
              f"{args.max_iterations}", file=sys.stderr)
        return 2
    if args.unroll > args.max_iterations:
        print(f"larpose export: error: --unroll {args.unroll} exceeds --max-iterations {args.max_iterations}",
              file=sys.stderr)
        return 2
    for module in ("torch", "onnx", "onnxscript", "onnxruntime"):
        if importlib.util.find_spec(module) is None:
            raise MissingExtraError("train", module)
    from export.export_bundle import main

    out = main(
        args.run_dir,
        args.out,
        quantize=args.quantize,
        default_iterations=args.iterations,
        max_iterations=args.max_iterations,
        unroll=args.unroll,
        translation_gain=args.translation_gain,
        samples_per_scene=args.samples_per_scene,
        data_dir=args.data,
        overwrite=args.overwrite,
    )
    print(out)
    return 0
