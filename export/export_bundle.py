"""`larpose export`: a trained run -> a model bundle (ONNX graphs, manifest, sample images).

1. Load RUN_DIR/apr.pt, pae.pt and rpr.pt (training.checkpoint); they must come from one run: same
   scenes, same dataset hash, and rpr.pt built on these very apr.pt and pae.pt files.
2. Wrap the models (export.graphs) and export each wrapper with ``torch.onnx.export(dynamo=True)``
   at opset ``OPSET``: static H = W = the training profile's crop, a dynamic "batch" dimension, the
   weights inside each .onnx file (one file per graph, no external data).
3. Check every graph under onnxruntime against torch on the sample images (``CHECK_RTOL``,
   ``CHECK_ATOL``); a mismatch fails the export.
   refine_unrolled.onnx chains `unroll` copies of refine_step.onnx (export.unroll) and is checked
   against refine_step run `unroll` times under onnxruntime, same tolerances.
4. Copy a few test-split images per scene into samples/ with their ground truth, write the scenes'
   top-down map from the training split (larpose.scene_map), and write the manifest
   (larpose.bundle.BundleManifest) with the run's measured test-split figures.
5. With ``quantize="int8"``, the float32 bundle is built in a temporary folder and
   ``quantize_bundle`` writes its dynamically quantized copy (export.quantize), marked ``quantized``.

The bundle is built in a temporary sibling folder and renamed into place
(``larpose.bundle.write_bundle``): a failing export leaves an existing bundle as it was.

``main`` does step 1 and picks the samples; ``export_models`` does steps 2-5 for any APR and RPR (the
service tests export untrained models with it).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch
from tqdm import tqdm

from larpose.bundle import (
    BATCH_DIM,
    POSE_CONVENTION,
    REFINE_UNROLLED,
    BundleManifest,
    DatasetInfo,
    Preprocess,
    Sample,
    bundle_id_for,
    graph_io,
    graph_spec,
    write_bundle,
)
from larpose.data.index import load_split
from larpose.data.labels_csv import LabelTable
from larpose.errors import BundleError, CheckpointError, DatasetFormatError
from larpose.provenance import dataset_labels_hash, package_versions, utc_now
from larpose.scene_map import build_scene_map, write_scene_map
from export.graphs import build_graphs
from export.quantize import QUANTIZE_MODES, quantize_bundle
from export.signature import CHECK_ATOL, CHECK_RTOL, graph_signature, opset_of
from export.unroll import write_unrolled
import models
from models import pose_torch
from models.ms_transformer import MSTransformer
from models.pae_rpr import PAERPR, with_translation_gain
from training.checkpoint import load_checkpoint
from training.loop import parent_record
from training.transforms import ImageConfig, load_rgb, test_transform

log = logging.getLogger(__name__)

OPSET = 20
"""ONNX opset of every graph: 20 for its ``Gelu`` operator (torchlib exports ``F.gelu`` as one node, which
onnxruntime runs as one kernel; at 18 it is five, Div, Erf, Add, Mul, Mul, left unfused next to int8 matrix
products)."""
EXPORT_PACKAGES = ("larpose", "python", "torch", "onnx", "onnxscript", "onnxruntime", "numpy")
"""The versions a manifest records."""
STAGE_FILES = {"apr": "apr.pt", "pae": "pae.pt", "rpr": "rpr.pt"}
"""Run stage -> checkpoint file in RUN_DIR (what ``larpose train all`` writes)."""
_QUIET_LOGGERS = (
    "onnx_ir",  # logs every deduplicated initializer at INFO
    "onnxscript",  # logs each skipped constant folding and rewrite at INFO
    "torch.onnx._internal.exporter._registration",  # warns that torchvision's ops (unused) are missing
)
_EXPORTER_NOISE = (
    # torch.export's pytree internals and the dynamic-shape renamer warn about themselves.
    (FutureWarning, r".*LeafSpec.*"),
    (UserWarning, r".*The axis name: .* will not be used.*"),
)


@dataclass
class Run:
    """The models of a finished run and their checkpoints (state dicts dropped)."""

    run_dir: Path
    apr: MSTransformer
    rpr: PAERPR
    checkpoints: dict[str, dict[str, Any]]

    @property
    def scenes(self) -> list[str]:
        return list(self.checkpoints["apr"]["scenes"])

    @property
    def image(self) -> ImageConfig:
        return ImageConfig(**self.checkpoints["apr"]["train_config"]["image"])


def load_run(run_dir: str | Path) -> Run:
    """The APR and RPR of RUN_DIR, checked to belong together (CheckpointError naming the file)."""
    run_dir = Path(run_dir)
    paths = {stage: run_dir / name for stage, name in STAGE_FILES.items()}
    kinds = {"apr": "apr", "pae": "pae", "rpr": "pae_rpr"}
    checkpoints, loaded = {}, {}
    for stage, path in paths.items():
        if not path.is_file():
            raise CheckpointError(path, f"missing: train the {stage} stage first (larpose train all)")
        ckpt = load_checkpoint(path, kinds[stage])
        loaded[stage] = models.load(ckpt)
        ckpt.pop("state_dict")
        ckpt.pop("optimizer", None)
        checkpoints[stage] = ckpt
    apr_ckpt = checkpoints["apr"]
    for stage in ("pae", "rpr"):
        ckpt = checkpoints[stage]
        if list(ckpt["scenes"]) != list(apr_ckpt["scenes"]) or ckpt["dataset"]["hash"] != apr_ckpt["dataset"]["hash"]:
            raise CheckpointError(paths[stage], f"was trained on other scenes or data than {paths['apr'].name}")
    if checkpoints["rpr"].get("parents") != parent_record(run_dir, "apr", "pae"):
        raise CheckpointError(paths["rpr"], "was trained from other apr.pt / pae.pt files; retrain the rpr stage")
    return Run(run_dir, loaded["apr"], loaded["rpr"], checkpoints)


def pick_samples(labels: LabelTable, scenes: Sequence[str], per_scene: int) -> np.ndarray:
    """Rows of `labels` (a test split): `per_scene` frames of each scene, evenly spaced inside the
    scene's frames and away from both ends, in scene order."""
    rows = []
    for scene in scenes:
        frames = np.flatnonzero(labels.scene == scene)
        if len(frames) == 0:
            continue
        picks = np.linspace(0, len(frames) - 1, per_scene + 2)[1:-1].round().astype(int)
        rows.extend(frames[np.unique(picks)].tolist())
    return np.asarray(rows, dtype=np.int64)


def export_graph(module: torch.nn.Module, name: str, example: tuple[torch.Tensor, ...], path: Path,
                 visual_encoder: str) -> Path:
    """Export one wrapper to `path` (weights inside the file), batch dimension dynamic."""
    inputs, outputs = graph_io(visual_encoder)[name]
    batch = torch.export.Dim(BATCH_DIM)
    loggers = [logging.getLogger(logger_name) for logger_name in _QUIET_LOGGERS]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            for category, message in _EXPORTER_NOISE:
                warnings.filterwarnings("ignore", message=message, category=category)
            program = torch.onnx.export(
                module,
                example,
                dynamo=True,
                opset_version=OPSET,
                input_names=list(inputs),
                output_names=list(outputs),
                dynamic_shapes=tuple({0: batch} for _ in inputs),
                verbose=False,
            )
            program.save(str(path), external_data=False)
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)
    return path


def check_graph(path: Path, name: str, module: torch.nn.Module, example: tuple[torch.Tensor, ...],
                visual_encoder: str) -> float:
    """Max |onnxruntime - torch| over the outputs; BundleError beyond CHECK_RTOL / CHECK_ATOL."""
    inputs, outputs = graph_io(visual_encoder)[name]
    with torch.no_grad():
        expected = [t.numpy() for t in module(*example)]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    actual = session.run(list(outputs), {k: v.numpy() for k, v in zip(inputs, example)})
    worst = 0.0
    for output, want, got in zip(outputs, expected, actual):
        diff = np.abs(got.astype(np.float64) - want)
        worst = max(worst, float(diff.max()))
        excess = diff - (CHECK_ATOL + CHECK_RTOL * np.abs(want))
        if (excess > 0).any():
            raise BundleError(path, f"output {output!r} differs from torch by up to {diff.max():.3g} "
                                    f"(allowed {CHECK_ATOL:g} + {CHECK_RTOL:g} * |torch|)")
    return worst


def example_inputs(apr: MSTransformer, rpr: PAERPR, images_b3hw: torch.Tensor,
                   scene_b: torch.Tensor) -> dict[str, tuple[torch.Tensor, ...]]:
    """Real inputs of every graph: the images, and the APR's latents and pose of the true scene."""
    with torch.no_grad():
        latents = apr.encode(images_b3hw)
        out = apr.decode(latents, scene_b)
    refine = (out.latent_x, out.latent_q, pose_torch.normalize_pose(out.pose), scene_b)
    examples = {"apr": (images_b3hw,),
                "refine_step": refine + (latents.memory,) if rpr.config.uses_memory else refine}
    if rpr.visual_encoder is not None:
        examples["image_encoder"] = (images_b3hw,)
    return examples


def run_metrics(run: Run) -> dict[str, Any] | None:
    """The run's test-split figures of the torch reference pipeline (rpr.pt's metrics): the APR
    alone and after each refinement iteration, per scene and in total."""
    test = run.checkpoints["rpr"].get("metrics", {}).get("test")
    if not test:
        return None
    return {
        "source": "rpr.pt metrics: training.evaluate (torch, float32) on the test split",
        "split": "test",
        "methods": test,
    }


@dataclass(frozen=True)
class SampleImage:
    """An image to ship in the bundle's samples/ (and to trace the graphs with), with its ground truth."""

    path: Path
    scene: str
    t: tuple[float, float, float]
    q: tuple[float, float, float, float]


def export_models(
    apr: MSTransformer,
    rpr: PAERPR,
    out_dir: str | Path,
    *,
    scenes: Sequence[str],
    image: ImageConfig,
    samples: Sequence[SampleImage],
    train_labels: LabelTable,
    training: dict[str, Any],
    dataset: DatasetInfo,
    metrics: dict[str, Any] | None = None,
    quantize: str | None = None,
    default_iterations: int = 3,
    max_iterations: int = 10,
    unroll: int = 3,
    overwrite: bool = False,
) -> Path:
    """Write the bundle of `apr` and `rpr` (the steps of the module docstring) to `out_dir`.

    `samples` go to samples/ and trace the graphs; `train_labels` give the scene map; `training`,
    `dataset` and `metrics` go into the manifest as they are. `unroll`: N of the refine_unrolled
    graph (N refine steps in one call; 2 <= N <= max_iterations).
    """
    if quantize is not None and quantize not in QUANTIZE_MODES:
        raise ValueError(f"unknown quantization {quantize!r}; choose one of {QUANTIZE_MODES}")
    if not 0 < default_iterations <= max_iterations:
        raise ValueError(f"need 0 < default_iterations ({default_iterations}) <= max_iterations ({max_iterations})")
    if not 2 <= unroll <= max_iterations:
        raise ValueError(f"need 2 <= unroll ({unroll}) <= max_iterations ({max_iterations})")
    out_dir = Path(out_dir)
    scenes = list(scenes)
    mode = rpr.config.visual_encoder
    graphs = build_graphs(apr, rpr)

    def build(tmp: Path) -> BundleManifest:
        images = []
        manifest_samples: list[Sample] = []
        (tmp / "samples").mkdir()
        for sample in samples:
            if not sample.path.is_file():
                raise DatasetFormatError(sample.path, "sample image is missing")
            n = sum(s.scene == sample.scene for s in manifest_samples)
            file = f"samples/{sample.scene}-{n:03d}{sample.path.suffix.lower()}"
            shutil.copyfile(sample.path, tmp / file)
            images.append(test_transform(load_rgb(sample.path), image))
            manifest_samples.append(Sample(file=file, scene=sample.scene, t=sample.t, q=sample.q))
        images_b3hw = torch.stack(images)
        if len(images_b3hw) == 1:  # torch.export specialises a batch of one: trace with two
            images_b3hw = images_b3hw.repeat(2, 1, 1, 1)
        scene_b = torch.tensor([scenes.index(s.scene) for s in manifest_samples], dtype=torch.int64)
        scene_b = scene_b.repeat(len(images_b3hw) // len(scene_b))
        examples = example_inputs(apr, rpr, images_b3hw, scene_b)

        specs = {}
        for name, module in tqdm(graphs.items(), desc="export", unit="graph"):
            t0 = time.perf_counter()
            path = export_graph(module, name, examples[name], tmp / f"{name}.onnx", mode)
            if opset_of(path) != OPSET:
                raise BundleError(path, f"the exporter wrote opset {opset_of(path)}, not {OPSET}")
            diff = check_graph(path, name, module, examples[name], mode)
            log.info("%s: exported in %.1f s, %.1f MB, max |onnxruntime - torch| %.2g",
                     name, time.perf_counter() - t0, path.stat().st_size / 1e6, diff)
            specs[name] = graph_spec(tmp, path.name, *graph_signature(path))
        names = graph_io(mode)["refine_step"][0]
        specs[REFINE_UNROLLED] = write_unrolled(tmp, specs["refine_step"], unroll,
                                                {k: v.numpy() for k, v in zip(names, examples["refine_step"])})

        return BundleManifest(
            bundle_id=bundle_id_for(specs),
            created_utc=utc_now(),
            scenes=scenes,
            visual_encoder=mode,
            preprocess=Preprocess(resize_shorter=image.resize, crop_size=image.crop, mean=image.mean, std=image.std),
            graphs=specs,
            opset=OPSET,
            default_iterations=default_iterations,
            max_iterations=max_iterations,
            pose_convention=POSE_CONVENTION,
            training=training,
            dataset=dataset,
            versions=package_versions(EXPORT_PACKAGES),
            metrics=metrics,
            samples=manifest_samples,
            scene_map=write_scene_map(tmp, build_scene_map(train_labels, scenes)),
        )

    if quantize is None:
        return write_bundle(out_dir, build, overwrite=overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out_dir.parent, prefix=f".{out_dir.name}.fp32.") as work:
        return quantize_bundle(write_bundle(Path(work) / "fp32", build), out_dir, quantize, overwrite=overwrite)


def main(
    run_dir: str | Path,
    out_dir: str | Path,
    quantize: str | None = None,
    *,
    default_iterations: int = 3,
    max_iterations: int = 10,
    unroll: int = 3,
    translation_gain: float = 1.0,
    samples_per_scene: int = 1,
    data_dir: str | Path | None = None,
    overwrite: bool = False,
) -> Path:
    """Export RUN_DIR into the bundle folder `out_dir`; returns `out_dir`.

    `data_dir`: the dataset the run was trained on (default: the folder recorded in the
    checkpoints); its labels must hash as recorded. Samples come from its test split.
    `unroll`: N of the refine_unrolled graph (N refine steps in one call; 2 <= N <= max_iterations).
    `translation_gain`: the refine graphs' share of the regressed translation (``PAERPR.translation_gain``),
    recorded as the manifest's ``training.rpr.translation_gain``.
    """
    if samples_per_scene < 1:
        raise ValueError(f"samples_per_scene must be >= 1, got {samples_per_scene}")
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise BundleError(out_dir, "already exists; pass --overwrite to replace it")
    started = time.perf_counter()
    run = load_run(run_dir)
    with_translation_gain(run.rpr, translation_gain)
    recorded = run.checkpoints["apr"]["dataset"]
    data_dir = Path(data_dir if data_dir is not None else recorded["dir"])
    if not data_dir.is_dir():
        raise DatasetFormatError(data_dir, "the run's dataset folder is missing (pass --data DIR)")
    if dataset_labels_hash(data_dir) != recorded["hash"]:
        raise DatasetFormatError(data_dir, f"labels differ from those {run.run_dir / STAGE_FILES['apr']} was "
                                           f"trained on (dataset hash {recorded['hash'][:12]})")
    test = load_split(data_dir, "test")
    rows = pick_samples(test, run.scenes, samples_per_scene)
    if len(rows) == 0:
        raise DatasetFormatError(data_dir / "labels" / "test.csv", "no test frame of the run's scenes")
    for row in rows:
        if not (data_dir / test.img_path[row]).is_file():
            raise DatasetFormatError(data_dir / test.img_path[row], "test image listed in labels/test.csv is missing")
    samples = [SampleImage(data_dir / test.img_path[row], str(test.scene[row]), tuple(test.t[row]), tuple(test.q[row]))
               for row in rows]
    training = {
        stage: {k: ckpt[k] for k in ("kind", "model_config", "train_config", "epoch", "step", "versions")}
        | ({"components": ckpt["components"]} if "components" in ckpt else {})
        for stage, ckpt in run.checkpoints.items()
    }
    training["rpr"]["translation_gain"] = run.rpr.translation_gain
    export_models(
        run.apr, run.rpr, out_dir, scenes=run.scenes, image=run.image, samples=samples,
        train_labels=load_split(data_dir, "train"), training=training,
        dataset=DatasetInfo(name=data_dir.resolve().name, hash=recorded["hash"]),
        # rpr.pt's figures are of the full steps; graphs with another gain get theirs from bench.bundle_accuracy.
        metrics=run_metrics(run) if translation_gain == 1.0 else None,
        quantize=quantize, default_iterations=default_iterations, max_iterations=max_iterations, unroll=unroll,
        overwrite=overwrite,
    )
    log.info("bundle %s written in %.1f s", out_dir, time.perf_counter() - started)
    return out_dir
