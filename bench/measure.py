"""`larpose bench`: every figure of the benchmark report in one run (step ``main``).

Sections, in the order they run (HTTP before anything imports torch, whose threads would compete
with the server for the cores):

1. In process, onnxruntime, batch 1: the service's ``Localizer`` (image encoded once) and the
   naive pipeline (``bench.sessions``: re-encoded every iteration, the paper's way) at each
   iteration count, per stage; their final poses compared.

Settings that are compared are timed interleaved (``bench.timing.time_interleaved``): on cores
shared with other work, load then falls on each alike and their ratios hold.
2. Batches of 1, 4 and 8 images through the graphs' dynamic batch dimension.
3. HTTP: a real ``larpose serve`` on loopback (``bench.http_load``): the HTTP overhead from
   alternating requests and in-process runs, then a bounded closed-loop load at each
   concurrency, its RSS sampled throughout.
4. int8 against float32: the bundle and its other precision (a given bundle, or the int8 copy
   ``export.quantize.quantize_bundle`` writes of a float32 bundle).
5. Eager PyTorch against the float32 onnxruntime pipeline (``bench.eager``), when a training run
   is given; each engine at its faster thread count of 1 and the service's.
6. Matching against the bundle's reference views (``larpose.matching``), when it has them: the
   Localizer with and without it over the sample images, interleaved, and how often PnP was taken.

Sections 1-5 time the graphs alone (``Localizer(use_references=False)``, HTTP requests with
``match=false``), what the targets and eager torch compare; section 6 adds the matching stage.

``derived`` holds the ratios the targets (``bench.targets``) are judged on; ``bench.report``
writes bench.json, bench.md and the plots. Nothing is typed in: every number comes from this run.
"""

from __future__ import annotations

import importlib.util
import io
import itertools
import logging
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import psutil
from PIL import Image

from bench.http_load import rss_growth_bytes
from bench.machine import describe_machine, load_average
from bench.sessions import GraphSessions, localizer_timings
from bench.timing import Bench, time_interleaved
from larpose.bundle import BundleManifest, Sample, load_manifest
from larpose.errors import BundleError, UsageError
from larpose.fsio import read_json
from larpose.provenance import utc_now
from larpose.pose import orientation_error_deg, position_error_m
from larpose.preprocess import preprocess_image
from larpose.report.markdown import megabytes
from service.pipeline import Localizer, Pose
from service.settings import Settings

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
PAPER = {
    "refine_iteration_ms": 37.0,
    "model_size_mb": 86.0,
    "hardware": "NVIDIA GeForce GTX 1080 (8 GB)",
    "source": "Shavit & Keller, ICCVW 2025, 'Runtime and Memory Requirements': each iteration about 37 ms, "
              "comparable to an APR run (the image is encoded again); the PAE-based RPR model is 86 MB",
}
JPEG_QUALITY = 90
"""Quality of the JPEG copy of the sample image for the JPEG upload's HTTP overhead."""
TARGET_ITERATIONS = 3
"""The iteration count the per-iteration and end-to-end targets are judged at (bench.targets)."""
MEDIA_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp"}


@dataclass(frozen=True)
class BenchConfig:
    """How much to measure. ``BenchConfig.quick()`` is the same benchmark with small counts."""

    iterations: tuple[int, ...] = (0, 1, 3, 5)
    """Refinement iteration counts of the in-process cases (0, the bundle's default and
    TARGET_ITERATIONS are added, counts above the bundle's maximum dropped)."""
    repeats: int = 100
    """Timed rounds of the in-process cases (each round runs every case once, bench.timing), and
    paired HTTP/in-process requests; batch cases use max(3, repeats // 4) rounds."""
    warmup: int = 5
    batch_sizes: tuple[int, ...] = (1, 4, 8)
    concurrencies: tuple[int, ...] = (1, 2, 4, 8)
    duration_s: float = 10.0
    """Wall time per HTTP concurrency level."""
    max_requests: int = 3000
    """Requests per HTTP concurrency level at most."""
    eager_repeats: int = 20
    """Timed runs per eager-PyTorch case (eager runs are slow)."""
    threads: int | None = None
    """onnxruntime intra-op threads; None = the service default for one worker. Eager torch is also
    measured with 1 thread and compared at its faster count."""
    soak_s: float = 120.0
    """Wall time of the soak at the highest concurrency, after the levels (RSS growth)."""
    rss_interval_s: float = 0.05
    progress: bool = True

    @classmethod
    def quick(cls, **overrides: Any) -> BenchConfig:
        return replace(cls(repeats=20, warmup=2, eager_repeats=5, duration_s=2.0, max_requests=300, soak_s=5.0),
                       **overrides)



def _rss_bytes() -> int:
    return psutil.Process().memory_info().rss


def _bundle_info(bundle_dir: Path, manifest: BundleManifest) -> dict[str, Any]:
    graph_bytes = {name: sum((bundle_dir / f).stat().st_size for f in [spec.file, *(d.file for d in spec.data_files)])
                   for name, spec in manifest.graphs.items()}
    return {
        "dir": str(bundle_dir), "bundle_id": manifest.bundle_id, "visual_encoder": manifest.visual_encoder,
        "quantized": manifest.quantized, "scenes": len(manifest.scenes), "crop_size": manifest.preprocess.crop_size,
        "default_iterations": manifest.default_iterations, "opset": manifest.opset,
        "graph_bytes": graph_bytes, "models_bytes": sum(graph_bytes.values()),
        "total_bytes": sum((bundle_dir / f).stat().st_size for f in [*manifest.files(), "manifest.json"]),
    }


def _sample_images(bundle_dir: Path, manifest: BundleManifest) -> list[tuple[str, Image.Image]]:
    if not manifest.samples:
        raise BundleError(bundle_dir / "manifest.json", "has no sample images to benchmark with")
    out = []
    for sample in manifest.samples:
        with Image.open(bundle_dir / sample.file) as im:
            out.append((sample.file, im.convert("RGB")))
    return out


def _max_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64))))


def _pose_vector(pose: Pose) -> np.ndarray:
    return np.array([*pose.position_m, *pose.quaternion_wxyz], dtype=np.float64)


def _in_process(localizer: Localizer, sessions: GraphSessions, image: Image.Image, iterations: list[int],
                config: BenchConfig) -> dict[str, Any]:
    """The service's Localizer and the naive pipeline at each iteration count; with a refine_unrolled
    graph, also the Localizer running every step through refine_step ("single_steps") at the counts
    the fused graph serves, all interleaved."""
    benches = [Bench("encode_once", n, lambda n=n: localizer_timings(localizer, image, n)) for n in iterations]
    benches += [Bench("naive", n, lambda n=n: sessions.naive(image, n)[1]) for n in iterations]
    unrolled = localizer.manifest.unrolled_iterations
    single = None
    if unrolled is not None:
        single = Localizer(localizer.bundle_dir, localizer.manifest, localizer.threads, use_unrolled=False,
                           use_references=localizer.matcher is not None)
        benches += [Bench("single_steps", n, lambda n=n: localizer_timings(single, image, n))
                    for n in iterations if n >= unrolled]
    cases = time_interleaved(benches, repeats=config.repeats, warmup=config.warmup, desc="in-process",
                             progress=config.progress)
    deepest = max(iterations)
    return {
        "unrolled_iterations": unrolled,
        "encode_once": [asdict(c) for c in cases if c.pipeline == "encode_once"],
        "naive": [asdict(c) for c in cases if c.pipeline == "naive"],
        "single_steps": [asdict(c) for c in cases if c.pipeline == "single_steps"],
        "single_steps_vs_encode_once_max_abs": None if single is None else _max_abs(
            _pose_vector(localizer.localize(image, deepest).pose),
            _pose_vector(single.localize(image, deepest).pose)),
        "naive_vs_encode_once_max_abs": _max_abs(_pose_vector(localizer.localize(image, deepest).pose),
                                                 sessions.naive(image, deepest)[0]),
        "parity_iterations": deepest,
    }


def _image_batch(images: list[Image.Image], manifest: BundleManifest, batch: int) -> np.ndarray:
    """`batch` preprocessed images (B, 3, H, W), the samples in turn."""
    x_n3hw = np.stack([preprocess_image(im, manifest.preprocess) for im in images])
    return np.ascontiguousarray(x_n3hw[np.arange(batch) % len(x_n3hw)])


def _batches(sessions: GraphSessions, images: list[Image.Image], manifest: BundleManifest,
             config: BenchConfig) -> list[dict[str, Any]]:
    n = manifest.default_iterations
    benches = []
    for batch in config.batch_sizes:
        x_b3hw = _image_batch(images, manifest, batch)
        benches.append(Bench("batched", n, lambda x=x_b3hw: sessions.batched(x, n)[1], batch=batch))
    cases = time_interleaved(benches, repeats=max(3, config.repeats // 4), warmup=1, desc="batches",
                             progress=config.progress)
    return [asdict(c) for c in cases]


def _served_threads(served: Loaded, images: list[Image.Image], threads: int, config: BenchConfig
                    ) -> dict[str, Any]:
    """The served bundle at 1, 2 and the service's intra-op thread counts, interleaved: batch 1 with the
    APR alone and with the bundle's default iterations, and the largest batch of ``config.batch_sizes``."""
    counts = sorted({1, min(2, psutil.cpu_count(logical=False) or 1), threads})
    loaded = {t: served if t == threads else Loaded.of(served.bundle_dir, served.manifest, t) for t in counts}
    n, batch = served.manifest.default_iterations, max(config.batch_sizes)
    x_b3hw = _image_batch(images, served.manifest, batch)
    benches = [(t, bench) for t in counts for bench in (
        Bench("served", 0, lambda t=t: localizer_timings(loaded[t].localizer, images[0], 0)),
        Bench("served", n, lambda t=t: localizer_timings(loaded[t].localizer, images[0], n)),
        Bench("batched", n, lambda t=t: loaded[t].sessions.batched(x_b3hw, n)[1], batch=batch))]
    cases = time_interleaved([bench for _, bench in benches], repeats=max(3, config.repeats // 2),
                             warmup=config.warmup, desc="served bundle by threads", progress=config.progress)
    return {"service_threads": threads, "batch": batch,
            "cases": [asdict(c) | {"threads": t} for c, (t, _) in zip(cases, benches)]}


def jpeg_copy(image: Image.Image, quality: int = JPEG_QUALITY) -> bytes:
    """`image` encoded as a baseline JPEG (what a camera or a browser uploads), in memory."""
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def _http(bundle_dir: Path, image_file: Path, localizer: Localizer, image: Image.Image, threads: int,
          iterations: int, config: BenchConfig, work_dir: Path) -> dict[str, Any]:
    from bench.http_load import ServerSettings, Upload, load_test

    defaults = Settings.model_fields
    server = ServerSettings(bundle_dir=bundle_dir, threads=threads, workers=1,
                            inference_concurrency=defaults["inference_concurrency"].default,
                            max_queued=defaults["max_queued"].default, warmup_runs=defaults["warmup_runs"].default)
    media_type = MEDIA_TYPES.get(image_file.suffix.lower(), "application/octet-stream")
    jpeg = jpeg_copy(image)
    with Image.open(io.BytesIO(jpeg)) as decoded:
        jpeg_image = decoded.convert("RGB")
    uploads = [Upload(image_file.suffix.lower().lstrip("."), image_file.read_bytes(), media_type,
                      lambda: localizer.localize(image, iterations).timings.total_ms),
               Upload("jpeg", jpeg, "image/jpeg", lambda: localizer.localize(jpeg_image, iterations).timings.total_ms)]
    result = load_test(server, uploads[0].body, media_type, iterations, list(config.concurrencies),
                       config.duration_s, config.max_requests, work_dir, uploads, paired_repeats=config.repeats,
                       soak_s=config.soak_s, rss_interval_s=config.rss_interval_s, progress=config.progress)
    out = asdict(result)
    out["server"]["bundle_dir"] = str(bundle_dir)
    out["iterations"] = iterations
    out["image"] = {"file": image_file.name, "bytes": image_file.stat().st_size, "media_type": media_type}
    out["uploads"] = {u.name: {"bytes": len(u.body), "media_type": u.media_type, "size": list(image.size)}
                      for u in uploads}
    out["uploads"]["jpeg"]["quality"] = JPEG_QUALITY
    return out


@dataclass
class Loaded:
    """A bundle loaded for timing: its folder, manifest, Localizer and naive-pipeline sessions."""

    bundle_dir: Path
    manifest: BundleManifest
    localizer: Localizer
    sessions: GraphSessions

    @classmethod
    def of(cls, bundle_dir: Path, manifest: BundleManifest, threads: int) -> Loaded:
        return cls(bundle_dir, manifest, Localizer(bundle_dir, manifest, threads, use_references=False),
                   GraphSessions(bundle_dir, manifest, threads))


def _same_models(a: BundleManifest, b: BundleManifest, b_dir: Path) -> None:
    """b must be a as another precision: same scenes, preprocessing, encoder mode, training and data."""
    if (a.scenes, a.preprocess, a.visual_encoder, a.training, a.dataset) != (
            b.scenes, b.preprocess, b.visual_encoder, b.training, b.dataset):
        raise BundleError(b_dir / "manifest.json", "holds other models (scenes, preprocessing, training or data "
                                                   "differ) than the benchmarked bundle")


def _other_precision(main: Loaded, int8_dir: Path | None, fp32_dir: Path | None, threads: int,
                     work_dir: Path) -> tuple[Loaded | None, str]:
    """The benchmarked bundle's float32 or int8 counterpart, and where it came from (or why none).

    A float32 bundle is compared with `int8_dir`, or with the int8 copy export.quantize writes;
    an int8 bundle (the shipped default) only with a given `fp32_dir`."""
    if main.manifest.quantized:
        if fp32_dir is None:
            return None, ("the benchmarked bundle is int8 and no float32 bundle was given (--fp32-bundle DIR): "
                          "there is nothing to compare it with, and eager PyTorch has no float32 pipeline to face")
        other_dir, want_quantized, source = fp32_dir, False, "given (--fp32-bundle)"
    elif int8_dir is not None:
        other_dir, want_quantized, source = int8_dir, True, "given (--int8-bundle)"
    else:
        if importlib.util.find_spec("onnx") is None:
            return None, "no --int8-bundle given, and onnx (train extra) is not installed to quantize one"
        from export.quantize import quantize_bundle

        started = time.perf_counter()
        other_dir = quantize_bundle(main.bundle_dir, work_dir / "int8-bundle", "int8")
        want_quantized = True
        source = f"written by export.quantize.quantize_bundle in {time.perf_counter() - started:.1f} s"
    manifest = load_manifest(other_dir, verify=True)
    if manifest.quantized != want_quantized:
        raise BundleError(other_dir / "manifest.json",
                          f"is {'' if manifest.quantized else 'not '}quantized; "
                          f"expected {'an int8' if want_quantized else 'a float32'} bundle")
    _same_models(main.manifest, manifest, Path(other_dir))
    return Loaded.of(Path(other_dir), manifest, threads), source


def _precision(fp32: Loaded, int8: Loaded, source: str, samples: list[tuple[str, Image.Image]],
               truth: list[Sample], config: BenchConfig) -> dict[str, Any]:
    """float32 and int8 Localizers timed interleaved at 0 and the default iterations; poses compared
    on every sample of the benchmarked bundle (`truth`: their ground truth, in order)."""
    image = samples[0][1]
    n = fp32.manifest.default_iterations
    benches = [Bench(name, k, lambda loc=loaded.localizer, k=k: localizer_timings(loc, image, k))
               for name, loaded in (("fp32", fp32), ("int8", int8)) for k in sorted({0, n})]
    cases = time_interleaved(benches, repeats=config.repeats, warmup=config.warmup, desc="int8 vs fp32",
                             progress=config.progress)
    deviation, error = [], {"fp32": [], "int8": []}
    for (file, im), sample in zip(samples, truth):
        a, b = fp32.localizer.localize(im, n).pose, int8.localizer.localize(im, n).pose
        deviation.append({"file": file,
                          "position_m": float(position_error_m(a.position_m, b.position_m)),
                          "orientation_deg": float(orientation_error_deg(a.quaternion_wxyz, b.quaternion_wxyz))})
        for name, pose in (("fp32", a), ("int8", b)):
            error[name].append((float(position_error_m(pose.position_m, sample.t)),
                                float(orientation_error_deg(pose.quaternion_wxyz, sample.q))))
    return {
        "status": "measured", "source": source, "iterations": n,
        "fp32_bundle": _bundle_info(fp32.bundle_dir, fp32.manifest),
        "int8_bundle": _bundle_info(int8.bundle_dir, int8.manifest),
        "cases": [asdict(c) for c in cases if c.pipeline == "int8"],
        "fp32_cases": [asdict(c) for c in cases if c.pipeline == "fp32"], "deviation_from_fp32": deviation,
        "sample_median_error": {name: {"position_m": float(np.median([e[0] for e in v])),
                                       "orientation_deg": float(np.median([e[1] for e in v])), "count": len(v)}
                                for name, v in error.items()},
    }


def _eager(run_dir: Path | None, fp32: Loaded | None, served: Loaded, image: Image.Image, threads: int,
           config: BenchConfig) -> dict[str, Any]:
    """Eager torch against the float32 onnxruntime pipeline, each engine at its faster thread count.

    First both engines at the default iterations with 1 and `threads` intra-op threads (OpenMP's
    spinning makes several torch threads far slower than one while other work shares the cores);
    then, at each engine's faster count, APR alone, the default iterations and the naive flow of
    both, interleaved (with the served bundle at the service's threads, when that one is int8)."""
    if run_dir is None:
        return {"status": "skipped", "note": "no --run RUN_DIR given: eager PyTorch needs the run's checkpoints"}
    if importlib.util.find_spec("torch") is None:
        return {"status": "skipped", "note": "torch is not installed (the train extra): eager PyTorch not measured"}
    if fp32 is None:
        return {"status": "skipped", "note": "the benchmarked bundle is int8 and no float32 bundle was given "
                                             "(--fp32-bundle DIR): no float32 onnxruntime pipeline to compare with"}
    from bench.eager import EagerPipeline

    eager = EagerPipeline(run_dir, fp32.manifest)
    n = fp32.manifest.default_iterations
    counts = dict(repeats=config.eager_repeats, warmup=config.warmup, progress=config.progress)
    thread_counts = sorted({1, threads})
    ort = {t: fp32 if t == threads else Loaded.of(fp32.bundle_dir, fp32.manifest, t) for t in thread_counts}
    sweep = time_interleaved(
        [Bench("eager", n, lambda t=t: eager.localize(image, n, t)[1]) for t in thread_counts]
        + [Bench("onnxruntime", n, lambda t=t: localizer_timings(ort[t].localizer, image, n)) for t in thread_counts],
        desc="threads: eager vs onnxruntime", **counts)
    sweep_rows = [asdict(c) | {"threads": t} for c, t in zip(sweep, thread_counts * 2)]

    def fastest(engine: str) -> int:
        rows = [r for r in sweep_rows if r["pipeline"] == engine]
        return min(rows, key=lambda r: r["stages"]["total"]["p50_ms"])["threads"]

    t_torch, t_ort = fastest("eager"), fastest("onnxruntime")
    best = ort[t_ort]
    benches = [
        Bench("eager", 0, lambda: eager.localize(image, 0, t_torch)[1]),
        Bench("eager", n, lambda: eager.localize(image, n, t_torch)[1]),
        Bench("eager_naive", n, lambda: eager.naive(image, n, t_torch)[1]),
        Bench("encode_once", 0, lambda: localizer_timings(best.localizer, image, 0)),
        Bench("encode_once", n, lambda: localizer_timings(best.localizer, image, n)),
        Bench("naive", n, lambda: best.sessions.naive(image, n)[1]),
    ]
    if served is not fp32:
        benches.append(Bench("served", n, lambda: localizer_timings(served.localizer, image, n)))
    by_name = {(c.pipeline, c.iterations): asdict(c)
               for c in time_interleaved(benches, desc="eager vs onnxruntime", **counts)}
    ort_pose = _pose_vector(fp32.localizer.localize(image, n).pose)
    return {
        "status": "measured", "run_dir": str(run_dir), "onnxruntime_bundle": fp32.manifest.bundle_id,
        "iterations": n, "threads": t_torch, "onnxruntime_threads": t_ort, "thread_sweep": sweep_rows,
        "cases": [by_name[("eager", 0)], by_name[("eager", n)]], "naive": by_name[("eager_naive", n)],
        "ort_cases": [by_name[("encode_once", 0)], by_name[("encode_once", n)]], "ort_naive": by_name[("naive", n)],
        "served": by_name.get(("served", n)),
        "parity_max_abs": {"encode_once": _max_abs(eager.localize(image, n, t_torch)[0], ort_pose),
                           "naive": _max_abs(eager.naive(image, n, t_torch)[0], ort_pose)},
    }


def _matching(served: Loaded, samples: list[tuple[str, Image.Image]], iterations: int,
              config: BenchConfig) -> dict[str, Any]:
    """The Localizer with the bundle's reference views against the graphs alone (served), both at
    `iterations`, cycling over the sample images, interleaved; the samples' errors with matching."""
    if served.manifest.reference_views is None:
        return {"status": "skipped", "note": "the bundle has no reference views"}
    matched = Localizer(served.bundle_dir, served.manifest, served.localizer.threads)

    def cycling(localizer: Localizer):
        turn = itertools.count()
        return lambda: localizer_timings(localizer, samples[next(turn) % len(samples)][1], iterations)

    cases = time_interleaved([Bench("graphs", iterations, cycling(served.localizer)),
                              Bench("matched", iterations, cycling(matched))],
                             repeats=config.repeats, warmup=config.warmup, desc="matching", progress=config.progress)
    per_sample = []
    for (name, image), truth in zip(samples, served.manifest.samples):
        result = matched.localize(image, iterations)
        pose = _pose_vector(result.pose)
        per_sample.append({"image": name, "accepted": result.match.accepted, "inliers": result.match.inliers,
                           "position_error_m": float(position_error_m(pose[:3], np.array(truth.t))),
                           "orientation_error_deg": float(orientation_error_deg(pose[3:], np.array(truth.q)))})
    return {"iterations": iterations, "cases": [asdict(c) for c in cases], "samples": per_sample,
            "reference_views": served.manifest.reference_views.file,
            "reference_views_bytes": (served.bundle_dir / served.manifest.reference_views.file).stat().st_size}


def _find(cases: list[dict[str, Any]], iterations: int) -> dict[str, Any]:
    return next(c for c in cases if c["iterations"] == iterations)


def derive(results: dict[str, Any]) -> dict[str, Any]:
    """The ratios and differences the targets and the report quote, from the measured sections."""
    once, naive = results["in_process"]["encode_once"], results["in_process"]["naive"]
    single = results["in_process"]["single_steps"]
    counts = [c["iterations"] for c in once]
    judged = TARGET_ITERATIONS if TARGET_ITERATIONS in counts else max(counts)
    d: dict[str, Any] = {}
    for name, cases in (("encode_once", once), ("naive", naive)):
        case = _find(cases, judged)
        apr_p50 = case["stages"]["apr"]["p50_ms"]
        d[f"{name}_iteration_vs_apr"] = [s["p50_ms"] / apr_p50 for s in case["per_iteration"].get("iteration", [])]
        d[f"{name}_iteration_p50_ms"] = [s["p50_ms"] for s in case["per_iteration"].get("iteration", [])]
        d[f"{name}_apr_p50_ms"] = apr_p50
        d[f"{name}_total_vs_apr_only"] = {str(c["iterations"]): c["stages"]["total"]["p50_ms"]
                                          / _find(cases, 0)["stages"]["total"]["p50_ms"] for c in cases}
    d["iteration_cases"] = judged
    zero = _find(once, 0)["stages"]["total"]["p50_ms"]
    d["single_steps_total_vs_apr_only"] = {str(c["iterations"]): c["stages"]["total"]["p50_ms"] / zero for c in single}
    d["single_steps_vs_encode_once_refine"] = {
        str(c["iterations"]): c["stages"]["refine_step_sum"]["p50_ms"]
        / _find(once, c["iterations"])["stages"]["refine_step_sum"]["p50_ms"] for c in single}
    d["naive_vs_encode_once_total"] = {str(c["iterations"]): _find(naive, c["iterations"])["stages"]["total"]["p50_ms"]
                                       / c["stages"]["total"]["p50_ms"] for c in once}
    http = results["http"]
    d["http_overhead_p50_ms"] = {name: p["overhead_p50_ms"] for name, p in http["paired"].items()}
    d["decode_p50_ms"] = {name: p["decode"]["p50_ms"] for name, p in http["paired"].items()}
    soak = next(phase for phase in http["phases"] if phase[0] == "soak")
    d["soak_rss_growth_bytes"] = rss_growth_bytes(http["rss_samples"], soak[1], soak[2])
    d["service_peak_rss_bytes"] = http["peak_rss_bytes"]
    d["service_ready_rss_bytes"] = http["ready_rss_bytes"]
    eager = results["eager"]
    if eager["status"] == "measured":
        n = eager["iterations"]
        ort_case, torch_case = _find(eager["ort_cases"], n), _find(eager["cases"], n)
        d["eager_vs_ort_total"] = torch_case["stages"]["total"]["p50_ms"] / ort_case["stages"]["total"]["p50_ms"]
        d["eager_vs_ort_stage"] = {stage: torch_case["stages"][stage]["p50_ms"] / ort_case["stages"][stage]["p50_ms"]
                                   for stage in ("preprocess", "apr", "image_encode", "refine_step")
                                   if stage in torch_case["stages"] and stage in ort_case["stages"]}
        d["eager_naive_vs_ort_naive_total"] = (eager["naive"]["stages"]["total"]["p50_ms"]
                                               / eager["ort_naive"]["stages"]["total"]["p50_ms"])
        d["eager_naive_vs_ort_encode_once_total"] = (eager["naive"]["stages"]["total"]["p50_ms"]
                                                     / ort_case["stages"]["total"]["p50_ms"])
        sweep = {(r["pipeline"], r["threads"]): r["stages"]["total"]["p50_ms"] for r in eager["thread_sweep"]}
        d["eager_vs_ort_same_threads"] = {str(t): sweep[("eager", t)] / sweep[("onnxruntime", t)]
                                          for e, t in sweep if e == "eager"}
        served = ort_case if eager["served"] is None else eager["served"]  # None: the float32 bundle is served
        d["eager_vs_served_total"] = torch_case["stages"]["total"]["p50_ms"] / served["stages"]["total"]["p50_ms"]
    int8 = results["int8"]
    if int8["status"] == "measured":
        n = int8["iterations"]
        d["int8_vs_fp32_total"] = (_find(int8["cases"], n)["stages"]["total"]["p50_ms"]
                                   / _find(int8["fp32_cases"], n)["stages"]["total"]["p50_ms"])
        d["int8_vs_fp32_size"] = int8["int8_bundle"]["models_bytes"] / int8["fp32_bundle"]["models_bytes"]
    d["models_mb"] = megabytes(results["bundle"]["models_bytes"])
    d["models_vs_paper_size"] = d["models_mb"] / results["paper"]["model_size_mb"]
    return d


def rewrite_report(out_dir: str | Path) -> Path:
    """The report of the run in OUT_DIR/bench.json again, its figures kept and re-derived, its targets judged anew
    (after a change to a target or to the report); returns `out_dir`."""
    from bench.report import write_report
    from bench.targets import evaluate_targets

    out_dir = Path(out_dir)
    path = out_dir / "bench.json"
    if not path.is_file():
        raise UsageError(f"--report-only: {path}: no benchmark results to report (run `larpose bench --out {out_dir}`)")
    results = read_json(path)
    if results.get("schema_version") != SCHEMA_VERSION:
        raise UsageError(f"--report-only: {path}: schema version {results.get('schema_version')!r}, this benchmark "
                         f"writes {SCHEMA_VERSION}; measure again")
    results["derived"] = derive(results)
    results["targets"] = evaluate_targets(results)
    return write_report(results, out_dir)


def main(config: BenchConfig, bundle_dir: str | Path, out_dir: str | Path, run_dir: str | Path | None = None,
         int8_bundle_dir: str | Path | None = None, fp32_bundle_dir: str | Path | None = None) -> Path:
    """Measure everything (module docstring) for the bundle; write the report into `out_dir`; return it.

    `int8_bundle_dir` / `fp32_bundle_dir`: the benchmarked bundle in the other precision (the int8
    one is written when not given and the bundle is float32). `run_dir`: the training run, for
    eager PyTorch against the float32 bundle."""
    from bench.report import write_report
    from bench.targets import evaluate_targets

    bundle_dir, out_dir = Path(bundle_dir), Path(out_dir)
    started = time.perf_counter()
    machine = describe_machine()
    manifest = load_manifest(bundle_dir, verify=True)
    threads = config.threads or Settings.model_construct(threads=None, workers=1).intra_op_threads()
    iterations = sorted(k for k in set(config.iterations) | {0, manifest.default_iterations, TARGET_ITERATIONS}
                        if k <= manifest.max_iterations)
    samples = _sample_images(bundle_dir, manifest)
    image_file, image = samples[0]

    rss_before = _rss_bytes()
    t0 = time.perf_counter()
    served = Loaded.of(bundle_dir, manifest, threads)
    load = {"rss_before_bytes": rss_before, "rss_after_bytes": _rss_bytes(), "load_s": time.perf_counter() - t0,
            "what": "Localizer + the naive pipeline's sessions (each graph loaded twice)"}

    results: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION, "created_utc": utc_now(),
        "config": {**asdict(config), "threads": threads, "iterations": iterations, "image": image_file},
        "machine": machine, "bundle": _bundle_info(bundle_dir, manifest), "paper": PAPER, "load": load,
    }
    log.info("bench: bundle %s (%s, %d threads), in-process cases", manifest.bundle_id, manifest.visual_encoder,
             threads)
    results["in_process"] = _in_process(served.localizer, served.sessions, image, iterations, config)
    results["batch"] = _batches(served.sessions, [im for _, im in samples], manifest, config)
    results["threads"] = _served_threads(served, [im for _, im in samples], threads, config)
    with tempfile.TemporaryDirectory(prefix="larpose-bench-") as work:
        log.info("bench: HTTP load at concurrency %s", list(config.concurrencies))
        results["http"] = _http(bundle_dir, bundle_dir / image_file, served.localizer, image, threads,
                                manifest.default_iterations, config, Path(work))
        log.info("bench: float32 against int8")
        other, source = _other_precision(served, None if int8_bundle_dir is None else Path(int8_bundle_dir),
                                         None if fp32_bundle_dir is None else Path(fp32_bundle_dir), threads,
                                         Path(work))
        fp32 = served if not manifest.quantized else other
        if other is None:
            results["int8"] = {"status": "skipped", "note": source}
        else:
            results["int8"] = _precision(fp32, other if fp32 is served else served, source, samples,
                                         manifest.samples, config)
        log.info("bench: eager PyTorch")
        results["eager"] = _eager(None if run_dir is None else Path(run_dir), fp32, served, image, threads, config)
    log.info("bench: matching against the reference views")
    results["matching"] = _matching(served, samples, manifest.default_iterations, config)
    results["machine"]["load_average_end"] = load_average()
    results["elapsed_s"] = time.perf_counter() - started
    results["derived"] = derive(results)
    results["targets"] = evaluate_targets(results)
    write_report(results, out_dir)
    log.info("bench: report in %s after %.0f s", out_dir, results["elapsed_s"])
    return out_dir
