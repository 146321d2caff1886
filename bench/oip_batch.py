"""Images per second over HTTP with Open Inference Protocol v2 batches of B images.

    python -m bench.oip_batch [--bundle DIR] [--batches 1 4 8] [--rounds 10] [--requests 5]
                              [--iterations N] [--threads T] [--seed S] [--out FILE.json]

Starts a real ``larpose serve`` (one worker) on loopback, then POSTs binary-tensor OIP requests
(``/v2/models/larpose/infer``) of B of the bundle's sample images (cycled), one request at a time,
in `rounds` seeded shuffled rounds that each time every B `requests` times, so the batch sizes share
the same background load. Images per second = B x requests / their summed latency. Also reports
how far each batched pose lies from the same image's pose alone (B = 1): with an int8 bundle,
dynamic quantization scales activations over the whole batch. Prints figures and writes JSON;
asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.http_load import ServerProcess, ServerSettings
from larpose.argtypes import integer_at_least
from bench.report import write_or_print_json
from larpose.bundle import load_manifest
from larpose.metrics import pose_errors
from service.benchmarking import StageStats
from service.settings import DEFAULT_BUNDLE_DIR


def infer_request(images: list[bytes], iterations: int) -> tuple[bytes, dict[str, str]]:
    """Body and headers of an OIP v2 request with binary `image` data (as tritonclient sends it)."""
    data = b"".join(struct.pack("<I", len(image)) + image for image in images)
    header = json.dumps({
        "inputs": [{"name": "image", "datatype": "BYTES", "shape": [len(images)],
                    "parameters": {"binary_data_size": len(data)}}],
        "outputs": [{"name": "pose", "parameters": {"binary_data": False}}],
        "parameters": {"iterations": iterations},
    }).encode()
    return header + data, {"inference-header-content-length": str(len(header)),
                           "content-type": "application/octet-stream"}


def _poses(response: httpx.Response) -> np.ndarray:
    response.raise_for_status()
    (output,) = response.json()["outputs"]
    return np.asarray(output["data"], dtype=np.float64).reshape(output["shape"])


def measure(base_url: str, samples: list[bytes], batches: list[int], rounds: int, requests: int, iterations: int,
            rng: np.random.Generator) -> dict[str, Any]:
    bodies = {b: infer_request([samples[i % len(samples)] for i in range(b)], iterations) for b in batches}
    latency_ms: dict[int, list[float]] = {b: [] for b in batches}
    with httpx.Client(base_url=base_url, timeout=60, trust_env=False) as client:
        def post(batch: int) -> httpx.Response:
            body, headers = bodies[batch]
            return client.post("/v2/models/larpose/infer", content=body, headers=headers)

        for b in batches:  # warm-up, untimed
            post(b).raise_for_status()
        for _ in range(rounds):
            for b in rng.permutation(batches):
                for _ in range(requests):
                    start = time.perf_counter()
                    post(int(b)).raise_for_status()
                    latency_ms[int(b)].append((time.perf_counter() - start) * 1e3)
        alone = np.concatenate([_poses(client.post("/v2/models/larpose/infer", content=body, headers=headers))
                                for body, headers in (infer_request([s], iterations) for s in samples)])
        deviation = {}
        for b in batches:
            together = _poses(post(b))
            reference = alone[[i % len(samples) for i in range(b)]]
            pos, rot = pose_errors(together[:, :3], together[:, 3:], reference[:, :3], reference[:, 3:])
            deviation[b] = {"max_position_m": float(pos.max()), "max_orientation_deg": float(rot.max())}
    return {
        str(b): {"batch": b, "requests": len(latency_ms[b]),
                 "images_per_s": b * len(latency_ms[b]) / (sum(latency_ms[b]) / 1e3),
                 "latency_ms": asdict(StageStats.of(latency_ms[b])), "deviation_from_alone": deviation[b]}
        for b in batches
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.oip_batch", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE_DIR, help="model bundle folder")
    parser.add_argument("--batches", type=integer_at_least(1), nargs="+", default=[1, 4, 8])
    parser.add_argument("--rounds", type=integer_at_least(1), default=10)
    parser.add_argument("--requests", type=integer_at_least(1), default=5, help="requests per batch size and round")
    parser.add_argument("--iterations", type=integer_at_least(0), default=None,
                        help="refinement steps (default: the manifest's)")
    parser.add_argument("--threads", type=integer_at_least(1), default=1, help="onnxruntime intra-op threads")
    parser.add_argument("--seed", type=int, default=0, help="seeds the round order")
    parser.add_argument("--out", type=Path, default=None, help="JSON file to write (default: stdout)")
    args = parser.parse_args(argv)

    manifest = load_manifest(args.bundle)
    iterations = manifest.default_iterations if args.iterations is None else args.iterations
    samples = [(args.bundle / s.file).read_bytes() for s in manifest.samples]
    settings = ServerSettings(bundle_dir=args.bundle, threads=args.threads, workers=1, inference_concurrency=1,
                              max_queued=2, warmup_runs=2)
    with tempfile.TemporaryDirectory() as tmp, ServerProcess(settings, Path(tmp) / "serve.log") as server:
        figures = measure(server.base_url, samples, sorted(set(args.batches)), args.rounds, args.requests,
                          iterations, np.random.default_rng(args.seed))
    for row in figures.values():
        d = row["deviation_from_alone"]
        print(f"B={row['batch']}: {row['images_per_s']:.1f} images/s, p50 {row['latency_ms']['p50_ms']:.1f} ms per "
              f"request; max deviation from B=1 {d['max_position_m'] * 100:.2f} cm / {d['max_orientation_deg']:.2f} deg")
    result = {"bundle_id": manifest.bundle_id, "iterations": iterations, "threads": args.threads,
              "rounds": args.rounds, "seed": args.seed, "batches": figures}
    write_or_print_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
