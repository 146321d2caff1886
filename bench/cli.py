"""`larpose bench`: latency, throughput and memory of a bundle, in process and over HTTP (torch-free import).

The handler imports the benchmark (onnxruntime, the service) only when it runs; the eager-PyTorch
section imports torch only when a run is given and torch is installed.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

from larpose.argtypes import integer_at_least, positive_float
from larpose.errors import MissingExtraError

DEFAULT_OUT = Path("reports/bench")


def register(subparsers: argparse._SubParsersAction) -> None:
    bench = subparsers.add_parser(
        "bench",
        help="benchmark a bundle: per-stage latency, naive vs encode-once, batches, HTTP load, memory, int8, torch",
        description="Measure a model bundle in one run and write bench.json, bench.md and plots. Targets are "
        "judged and reported as met or missed; nothing is asserted. The HTTP part starts `larpose serve` "
        "on 127.0.0.1 only.",
    )
    bench.add_argument("--bundle", type=Path, default=None,
                       help="model bundle folder (default: the committed service/default_bundle)")
    bench.add_argument("--run", dest="run_dir", type=Path, default=None,
                       help="training run folder (apr.pt, rpr.pt) for eager PyTorch; skipped without it")
    bench.add_argument("--int8-bundle", type=Path, default=None,
                       help="int8 copy of a float32 --bundle to compare (default: quantize it, with the train extra)")
    bench.add_argument("--fp32-bundle", type=Path, default=None,
                       help="float32 original of an int8 --bundle (such as the default one): for the precision "
                            "comparison and for eager PyTorch against the same float32 pipeline")
    bench.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"report folder (default: {DEFAULT_OUT})")
    bench.add_argument("--repeats", type=integer_at_least(1), default=None,
                       help="timed runs per in-process case (default 100, --quick 20)")
    bench.add_argument("--duration", type=positive_float, default=None,
                       help="seconds per HTTP concurrency level (default 10, --quick 2)")
    bench.add_argument("--soak", type=positive_float, default=None,
                       help="seconds of the soak at the highest concurrency, for RSS growth (default 120, --quick 5)")
    bench.add_argument("--max-requests", type=integer_at_least(1), default=None,
                       help="requests per HTTP concurrency level at most (default 3000, --quick 300)")
    bench.add_argument("--threads", type=integer_at_least(1), default=None,
                       help="onnxruntime / torch intra-op threads (default: the service's, physical cores)")
    bench.add_argument("--quick", action="store_true", help="small counts: a check that runs in a minute or so")
    bench.add_argument("--report-only", action="store_true",
                       help="measure nothing: judge the targets again and rewrite the report from OUT/bench.json")
    bench.set_defaults(handler=_bench)


def _bench(args: argparse.Namespace) -> int:
    if args.report_only:
        from bench.measure import rewrite_report

        print(rewrite_report(args.out) / "bench.md")
        return 0
    for extra, module in (("serve", "onnxruntime"), ("serve", "fastapi"), ("serve", "uvicorn"),
                          ("serve", "pydantic_settings"), ("serve", "multipart"), ("serve", "psutil"),
                          ("dev", "httpx")):
        if importlib.util.find_spec(module) is None:
            raise MissingExtraError(extra, module)
    from bench.measure import BenchConfig, main
    from service.settings import DEFAULT_BUNDLE_DIR

    overrides = {k: v for k, v in (("repeats", args.repeats), ("duration_s", args.duration),
                                   ("max_requests", args.max_requests), ("threads", args.threads),
                                   ("soak_s", args.soak)) if v is not None}
    config = BenchConfig.quick(**overrides) if args.quick else BenchConfig(**overrides)
    out = main(config, args.bundle or DEFAULT_BUNDLE_DIR, args.out, run_dir=args.run_dir,
               int8_bundle_dir=args.int8_bundle, fp32_bundle_dir=args.fp32_bundle)
    print(out / "bench.md")
    return 0
