"""The graphs of several bundles timed against each other: an A/B of a graph-level change.

    python -m bench.graphs_ab BUNDLE [BUNDLE ...] [--rounds 600] [--threads 1] [--out FILE.json]

Every graph a bundle holds (apr, refine_step, refine_unrolled, ...) runs at batch 1 with the
service's session options (``larpose.sessions``) on fixed seeded inputs of its signature: a random
image, latents and image tokens drawn normal, poses with unit quaternions, scene 0. Each round
runs every (bundle, graph) once in a seeded shuffled order, so load from other work falls on all
of them alike; the p50 over the rounds is what to compare, bundle against bundle, within one run.
Bundles of different models may be given, but the inputs follow the first bundle's signature, so
their graphs must take the same shapes. Prints a table, writes JSON; asserts nothing.
"""

from __future__ import annotations

import argparse
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from bench.machine import describe_machine
from bench.report import write_or_print_json
from export.unroll import check_inputs
from larpose.bundle import BundleManifest, load_manifest
from larpose.sessions import cpu_session

WARMUP = 10
"""Untimed runs of each graph before the rounds."""


def graph_inputs(manifest: BundleManifest, seed: int = 0) -> dict[str, dict[str, np.ndarray]]:
    """Graph name -> feeds at batch 1 for every graph of a bundle's `manifest` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    feeds = {}
    for name, spec in manifest.graphs.items():
        if name.startswith("refine"):
            feeds[name] = check_inputs(manifest.graphs["refine_step"], batch=1, seed=seed)
        else:
            feeds[name] = {t.name: rng.standard_normal([1 if isinstance(d, str) else d for d in t.shape])
                           .astype(np.float32) for t in spec.inputs}
    return feeds


def time_graphs(bundles: list[Path], rounds: int, threads: int = 1, seed: int = 0) -> dict[str, Any]:
    """{"bundles": {dir: {"bundle_id", "graphs": {graph: {"p50_ms", "p90_ms"}}}}, "rounds", "threads"}."""
    if len({b.resolve() for b in bundles}) < len(bundles):
        raise ValueError(f"a bundle is named twice in {[str(b) for b in bundles]}")
    manifests = {b: load_manifest(b) for b in bundles}
    feeds = graph_inputs(manifests[bundles[0]], seed)
    sessions = {(str(b), g): cpu_session(b / manifests[b].graphs[g].file, threads)
                for b in bundles for g in feeds if g in manifests[b].graphs}
    for (_, graph), session in sessions.items():
        for _ in range(WARMUP):
            session.run(None, feeds[graph])
    times: dict[tuple[str, str], list[float]] = {key: [] for key in sessions}
    order, rng = list(sessions), random.Random(seed)
    for _ in tqdm(range(rounds), desc="graphs A/B", unit="round", leave=False):
        rng.shuffle(order)
        for key in order:
            start = time.perf_counter()
            sessions[key].run(None, feeds[key[1]])
            times[key].append((time.perf_counter() - start) * 1e3)
    out: dict[str, Any] = {"rounds": rounds, "threads": threads, "bundles": {}}
    for b in bundles:
        graphs = {g: {"p50_ms": float(np.median(times[(str(b), g)])),
                      "p90_ms": float(np.quantile(times[(str(b), g)], 0.9))}
                  for g in feeds if (str(b), g) in times}
        out["bundles"][str(b)] = {"bundle_id": manifests[b].bundle_id, "graphs": graphs}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.graphs_ab", description=__doc__.split("\n\n")[0])
    parser.add_argument("bundles", type=Path, nargs="+", help="bundle folders; the first one's signature sets the inputs")
    parser.add_argument("--rounds", type=int, default=600, help="timed runs of every graph")
    parser.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads per session")
    parser.add_argument("--seed", type=int, default=0, help="inputs and round order")
    parser.add_argument("--out", type=Path, default=None, help="JSON file (default: print)")
    args = parser.parse_args(argv)
    result = time_graphs(args.bundles, args.rounds, args.threads, args.seed)
    result["machine"] = describe_machine()
    for bundle, row in result["bundles"].items():
        print(f"{bundle} ({row['bundle_id']}): "
              + ", ".join(f"{g} {v['p50_ms']:.3f} ms" for g, v in row["graphs"].items()))
    write_or_print_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
