"""The model bundle: the one contract between export (writes it) and the service (reads it).

A bundle is a folder holding ``manifest.json`` (a :class:`BundleManifest`), the ONNX graphs it
lists and a few sample images::

    manifest.json          BundleManifest, written by ``write_bundle``
    apr.onnx               image [batch,3,H,W] -> scene_logp [batch,S], pose_all [batch,S,7],
                           latent_x_all [batch,S,D], latent_q_all [batch,S,D]
    image_encoder.onnx     (visual_encoder == "paper" only) image -> latent_x_all, latent_q_all
    refine_step.onnx       latent_x, latent_q [batch,D], pose [batch,7], scene int64 [batch]
                           -> refined_pose [batch,7] (q unit, w >= 0), rel_pose [batch,7] (raw)

    refine_unrolled.onnx   (optional) refine_step's inputs -> refined_poses [batch,N,7], rel_poses
                           [batch,N,7]: N refine steps in one graph call, each step's outputs in order
                           (N = ``BundleManifest.unrolled_iterations``, the static dimension 1)
    samples/*.png          test-split images, ground truth in ``manifest.samples``
    scene_map.json         (optional) the scenes' top-down maps, ``larpose.scene_map``
    reference_views.npz    (optional) keyframes with SIFT features and world points, ``larpose.matching``

With ``visual_encoder == "tokens"`` the APR also outputs ``memory`` [batch,M,D] (its image
tokens) and refine_step (and refine_unrolled) take it as a fifth input: computed once per image,
read by every step. The names are ``GRAPH_IO`` / ``graph_io``, the dtypes and shapes ``TENSORS``;
the manifest is checked against both, and the exporter, the service and the benchmarks read them
from here.

Poses are 7-vectors ``[t (3), q (4)]``: t the camera centre in the world frame (metres), q the
camera-to-world rotation, w first (see ``larpose.pose``). H = W = ``preprocess.crop_size``.

``load_manifest`` validates the JSON and every listed file, and checks every sha256, so a service
that loaded a bundle runs exactly the graphs that export wrote. This module is torch-free.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path, PurePosixPath
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from larpose.errors import BundleError, ChecksumMismatch
from larpose.fsio import atomic_dir, atomic_write_text
from larpose.provenance import file_sha256

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
BATCH_DIM = "batch"
"""The name of every graph's dynamic first dimension."""
GRAPH_NAMES = {
    "shared": ("apr", "refine_step"),
    "paper": ("apr", "image_encoder", "refine_step"),
    "tokens": ("apr", "refine_step"),
}
"""Graphs a bundle must list, per visual-encoder mode (besides OPTIONAL_GRAPHS, no others)."""
REFINE_UNROLLED = "refine_unrolled"
OPTIONAL_GRAPHS = (REFINE_UNROLLED,)
"""Graphs a bundle may list in any mode: refine_unrolled runs N refine steps in one call (the fixed
per-call cost of onnxruntime paid once); the service falls back to refine_step for other counts."""

GRAPH_IO = {
    "apr": (("image",), ("scene_logp", "pose_all", "latent_x_all", "latent_q_all")),
    "image_encoder": (("image",), ("latent_x_all", "latent_q_all")),
    "refine_step": (("latent_x", "latent_q", "pose", "scene"), ("refined_pose", "rel_pose")),
    REFINE_UNROLLED: (("latent_x", "latent_q", "pose", "scene"), ("refined_poses", "rel_poses")),
}
"""Input and output tensor names of each graph, in order ("shared" and "paper" bundles). The refined
pose is named ``refined_pose``, not ``pose``: ONNX forbids a graph output with the name of a graph input."""

MEMORY = "memory"
"""The APR's image tokens (batch, M, D): an APR output and a refine_step input of "tokens" bundles."""

TENSORS: dict[str, tuple[str, tuple[int | str, ...]]] = {
    "image": ("float32", (BATCH_DIM, 3, "H", "W")),
    "scene_logp": ("float32", (BATCH_DIM, "S")),
    "pose_all": ("float32", (BATCH_DIM, "S", 7)),
    "latent_x_all": ("float32", (BATCH_DIM, "S", "D")),
    "latent_q_all": ("float32", (BATCH_DIM, "S", "D")),
    MEMORY: ("float32", (BATCH_DIM, "M", "D")),
    "latent_x": ("float32", (BATCH_DIM, "D")),
    "latent_q": ("float32", (BATCH_DIM, "D")),
    "pose": ("float32", (BATCH_DIM, 7)),
    "scene": ("int64", (BATCH_DIM,)),
    "refined_pose": ("float32", (BATCH_DIM, 7)),
    "rel_pose": ("float32", (BATCH_DIM, 7)),
    "refined_poses": ("float32", (BATCH_DIM, "N", 7)),
    "rel_poses": ("float32", (BATCH_DIM, "N", 7)),
}
"""dtype and shape of every contract tensor. ``batch`` is the graphs' dynamic dimension; S is the
number of scenes and H = W the preprocess crop (both fixed by the manifest); D (the latent width)
and M (the number of image tokens) are whatever the models have, the same in every graph; N (the
refine steps of refine_unrolled) is static, 2 <= N <= max_iterations."""


def graph_io(visual_encoder: str) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    """GRAPH_IO of a bundle's visual-encoder mode: "tokens" adds MEMORY to the APR's outputs and
    to the refine graphs' inputs."""
    if visual_encoder != "tokens":
        return GRAPH_IO
    (apr_in, apr_out) = GRAPH_IO["apr"]
    refine = {name: (GRAPH_IO[name][0] + (MEMORY,), GRAPH_IO[name][1]) for name in ("refine_step", REFINE_UNROLLED)}
    return {"apr": (apr_in, apr_out + (MEMORY,))} | refine


POSE_CONVENTION = (
    "pose = [t (3), q (4)]: t is the camera centre in the world frame in metres; q is the "
    "camera-to-world rotation as a unit quaternion, w first (w, x, y, z), w >= 0. Relative poses: "
    "t_rel = t2 - t1 (world frame), R_rel = R1^T R2."
)
"""The text export writes into ``BundleManifest.pose_convention``."""

_HEX = frozenset("0123456789abcdef")


def _check_relative_file(value: str) -> str:
    """A bundle-relative POSIX path that cannot leave the bundle folder."""
    path = PurePosixPath(value)
    if not value or path.is_absolute() or "\\" in value or ".." in path.parts or value != str(path):
        raise ValueError(f"{value!r} is not a plain relative path inside the bundle")
    return value


def _check_sha256(value: str) -> str:
    if len(value) != 64 or not set(value) <= _HEX:
        raise ValueError(f"{value!r} is not a lowercase hex sha256 digest")
    return value


def _check_tensor(graph: str, tensor: TensorSpec, sizes: dict[str, int | str]) -> None:
    """ValueError unless `tensor` has its TENSORS dtype and shape; binds D and M in `sizes` on first sight."""
    if tensor.name not in TENSORS:
        raise ValueError(f"graph {graph!r} tensor {tensor.name!r} has no dtype and shape in the contract (TENSORS)")
    dtype, shape = TENSORS[tensor.name]
    bound = [sizes.setdefault(d, got) if isinstance(d, str) and d != BATCH_DIM else d
             for d, got in zip(shape, tensor.shape)]
    if tensor.dtype != dtype or len(tensor.shape) != len(shape) or tensor.shape != bound:
        symbolic = ", ".join(str(d) for d in shape)
        raise ValueError(f"graph {graph!r} tensor {tensor.name!r} is {tensor.dtype} {tensor.shape}; the contract "
                         f"says {dtype} [{symbolic}] with {', '.join(f'{k}={v}' for k, v in sizes.items())}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TensorSpec(_Strict):
    """One input or output of an ONNX graph."""

    name: str = Field(description="tensor name in the ONNX graph")
    dtype: Literal["float32", "int64"] = Field(description="element type")
    shape: list[int | str] = Field(description="dimensions; a string names a dynamic one, e.g. 'batch'")


class FileSpec(_Strict):
    """A file of the bundle with its checksum (e.g. an ONNX external-data file)."""

    file: str = Field(description="path relative to the bundle folder, POSIX separators")
    sha256: str = Field(description="lowercase hex sha256 of the file's bytes")

    @field_validator("file")
    @classmethod
    def _relative_file(cls, value: str) -> str:
        return _check_relative_file(value)

    @field_validator("sha256")
    @classmethod
    def _hex_digest(cls, value: str) -> str:
        return _check_sha256(value)


class GraphSpec(FileSpec):
    """An ONNX graph: its file, checksum, signature and external weight files."""

    inputs: list[TensorSpec] = Field(description="graph inputs in order")
    outputs: list[TensorSpec] = Field(description="graph outputs in order")
    data_files: list[FileSpec] = Field(
        default_factory=list, description="external-data weight files the graph loads, if any"
    )

    def input_names(self) -> list[str]:
        return [t.name for t in self.inputs]

    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]


class Preprocess(_Strict):
    """The test transform, identical to training's (see ``larpose.preprocess``)."""

    resize_shorter: int = Field(gt=0, description="bilinear resize so the shorter side has this many px")
    crop_size: int = Field(gt=0, description="side of the centre square crop in px (graph H = W)")
    mean: tuple[float, float, float] = Field(description="per-channel RGB mean on [0, 1] values")
    std: tuple[float, float, float] = Field(description="per-channel RGB std on [0, 1] values")

    @model_validator(mode="after")
    def _crop_fits(self) -> Preprocess:
        if self.crop_size > self.resize_shorter:
            raise ValueError(f"crop_size {self.crop_size} exceeds resize_shorter {self.resize_shorter}")
        if min(self.std) <= 0:
            raise ValueError(f"std must be positive, got {self.std}")
        return self


class Sample(_Strict):
    """A test-split image shipped with the bundle, with its ground-truth pose."""

    file: str = Field(description="image path relative to the bundle, e.g. 'samples/aisle-000.png'")
    scene: str = Field(description="scene name, one of manifest.scenes")
    t: tuple[float, float, float] = Field(description="camera centre in the world frame, metres")
    q: tuple[float, float, float, float] = Field(
        description="camera-to-world rotation, unit quaternion, w first, w >= 0"
    )

    @field_validator("file")
    @classmethod
    def _relative_file(cls, value: str) -> str:
        return _check_relative_file(value)


class DatasetInfo(_Strict):
    name: str = Field(description="dataset name")
    hash: str = Field(description="content hash of the dataset's labels the models were trained on")


class BundleManifest(_Strict):
    """``manifest.json`` of a bundle (schema version 1)."""

    schema_version: int = Field(default=SCHEMA_VERSION, description="manifest schema version")
    bundle_id: str = Field(description="'larpose-' + short digest of the graphs' sha256 (bundle_id_for)")
    created_utc: str = Field(description="ISO 8601 UTC time the bundle was written")
    scenes: list[str] = Field(min_length=1, description="scene names; the index is the scene id")
    visual_encoder: Literal["shared", "paper", "tokens"] = Field(
        description="'shared': the refiner uses the APR's latents; 'paper': a separate image_encoder graph; "
        "'tokens': the APR's latents and its image tokens (memory)"
    )
    preprocess: Preprocess
    graphs: dict[str, GraphSpec] = Field(description="ONNX graphs by role: apr, refine_step[, image_encoder]"
                                                    "[, refine_unrolled]")
    opset: int = Field(gt=0, description="ONNX opset of every graph")
    default_iterations: int = Field(ge=0, description="refinement steps when a request names none")
    max_iterations: int = Field(ge=0, description="largest number of refinement steps a request may ask")
    pose_convention: str = Field(description="the pose convention in words (POSE_CONVENTION)")
    training: dict[str, Any] = Field(description="configs of the trained stages (asdict of their dataclasses)")
    dataset: DatasetInfo
    versions: dict[str, str] = Field(description="package versions used for training and export")
    metrics: dict[str, Any] | None = Field(default=None, description="measured evaluation figures")
    samples: list[Sample] = Field(default_factory=list, description="sample test images with ground truth")
    quantized: bool = Field(default=False, description="whether the graphs' weights are quantized")
    scene_map: FileSpec | None = Field(
        default=None, description="the scenes' top-down maps (larpose.scene_map.SceneMap), if the bundle has them"
    )
    reference_views: FileSpec | None = Field(
        default=None, description="keyframes matched to refine by PnP (larpose.matching.ReferenceViews), if any"
    )

    @model_validator(mode="after")
    def _consistent(self) -> BundleManifest:
        if self.schema_version != SCHEMA_VERSION:
            raise ValueError(f"schema_version {self.schema_version} is not supported (expected {SCHEMA_VERSION})")
        if len(set(self.scenes)) != len(self.scenes):
            raise ValueError(f"scene names repeat: {self.scenes}")
        expected = set(GRAPH_NAMES[self.visual_encoder])
        if not expected <= set(self.graphs) <= expected | set(OPTIONAL_GRAPHS):
            raise ValueError(
                f"visual_encoder {self.visual_encoder!r} needs graphs {sorted(expected)} (optional: "
                f"{', '.join(OPTIONAL_GRAPHS)}), got {sorted(self.graphs)}"
            )
        sizes: dict[str, int | str] = {"S": len(self.scenes), "H": self.preprocess.crop_size,
                                       "W": self.preprocess.crop_size}
        for name, graph in self.graphs.items():
            want_in, want_out = graph_io(self.visual_encoder)[name]
            if tuple(graph.input_names()) != want_in or tuple(graph.output_names()) != want_out:
                raise ValueError(
                    f"graph {name!r} has inputs {graph.input_names()} and outputs {graph.output_names()}; "
                    f"the contract names inputs {list(want_in)} and outputs {list(want_out)}"
                )
            for tensor in graph.inputs + graph.outputs:
                _check_tensor(name, tensor, sizes)
        if self.default_iterations > self.max_iterations:
            raise ValueError(f"default_iterations {self.default_iterations} > max_iterations {self.max_iterations}")
        if REFINE_UNROLLED in self.graphs:
            steps = sizes["N"]  # bound by _check_tensor: both outputs are [batch, N, 7]
            if not isinstance(steps, int) or not 2 <= steps <= self.max_iterations:
                shapes = [t.shape for t in self.graphs[REFINE_UNROLLED].outputs]
                raise ValueError(f"{REFINE_UNROLLED} outputs have shapes {shapes}; the contract needs "
                                 f"[batch, N, 7] with a static 2 <= N <= max_iterations ({self.max_iterations})")
        for sample in self.samples:
            if sample.scene not in self.scenes:
                raise ValueError(f"sample {sample.file} names unknown scene {sample.scene!r}")
        return self

    @property
    def unrolled_iterations(self) -> int | None:
        """N of the refine_unrolled graph (refine steps per call); None when the bundle has none."""
        spec = self.graphs.get(REFINE_UNROLLED)
        return None if spec is None else int(spec.outputs[0].shape[1])

    @property
    def translation_gain(self) -> float:
        """The share of the regressed translation the refine graphs apply (``training.rpr.translation_gain``;
        1 in bundles exported before it was recorded)."""
        return float(self.training.get("rpr", {}).get("translation_gain", 1.0))

    def scene_id(self, name: str) -> int:
        """Index of scene `name`; ValueError listing the known scenes otherwise."""
        try:
            return self.scenes.index(name)
        except ValueError:
            raise ValueError(f"unknown scene {name!r}; known: {', '.join(self.scenes)}") from None

    def checksummed_files(self) -> list[FileSpec]:
        """Every file with a sha256 in the manifest: graphs, their external-data files, the scene map and
        the reference views."""
        files: list[FileSpec] = []
        for graph in self.graphs.values():
            files.append(FileSpec(file=graph.file, sha256=graph.sha256))
            files.extend(graph.data_files)
        return files + self._assets()

    def _assets(self) -> list[FileSpec]:
        return [spec for spec in (self.scene_map, self.reference_views) if spec is not None]

    def files(self) -> list[str]:
        """Every bundle-relative file the manifest lists (graphs, data files, assets, samples)."""
        return [f.file for f in self.checksummed_files()] + [s.file for s in self.samples]

    def asset_files(self) -> list[str]:
        """The bundle-relative files besides the graphs: the sample images, the scene map, the reference views."""
        return [s.file for s in self.samples] + [spec.file for spec in self._assets()]


def bundle_id_for(graphs: dict[str, GraphSpec]) -> str:
    """'larpose-' + the first 12 hex digits of a sha256 over the graphs' names and digests."""
    digest = hashlib.sha256()
    for name in sorted(graphs):
        digest.update(f"{name}={graphs[name].sha256};".encode())
        for data in graphs[name].data_files:
            digest.update(f"{data.file}={data.sha256};".encode())
    return f"larpose-{digest.hexdigest()[:12]}"


def file_spec(bundle_dir: str | Path, file: str) -> FileSpec:
    """FileSpec of `file` (relative to `bundle_dir`), with its sha256 computed now."""
    return FileSpec(file=file, sha256=file_sha256(Path(bundle_dir) / file))


def graph_spec(
    bundle_dir: str | Path,
    file: str,
    inputs: Iterable[TensorSpec],
    outputs: Iterable[TensorSpec],
    data_files: Iterable[str] = (),
) -> GraphSpec:
    """GraphSpec of an ONNX file already written into `bundle_dir`, checksums computed now."""
    return GraphSpec(
        file=file,
        sha256=file_sha256(Path(bundle_dir) / file),
        inputs=list(inputs),
        outputs=list(outputs),
        data_files=[file_spec(bundle_dir, f) for f in data_files],
    )


def _format_validation_error(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(top level)"
        parts.append(f"{where}: {err['msg']}")
    return "invalid manifest: " + "; ".join(parts)


def load_manifest(bundle_dir: str | Path, verify: bool = True) -> BundleManifest:
    """Read and validate ``bundle_dir/manifest.json``; check that every listed file exists.

    With `verify`, also recompute the sha256 of every graph and external-data file.
    Raises BundleError naming the offending file (the folder, the manifest or a listed file),
    or ChecksumMismatch naming the file whose bytes differ from the manifest.
    """
    bundle_dir = Path(bundle_dir)
    if not bundle_dir.is_dir():
        raise BundleError(bundle_dir, "bundle folder does not exist")
    manifest_path = bundle_dir / MANIFEST_NAME
    try:
        text = manifest_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BundleError(manifest_path, "missing: not a model bundle") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise BundleError(manifest_path, f"cannot read: {exc}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BundleError(manifest_path, f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    try:
        manifest = BundleManifest.model_validate(raw)
    except ValidationError as exc:
        raise BundleError(manifest_path, _format_validation_error(exc)) from None
    for file in manifest.files():
        if not (bundle_dir / file).is_file():
            raise BundleError(bundle_dir / file, f"listed in {MANIFEST_NAME} but missing")
    if verify:
        for spec in manifest.checksummed_files():
            actual = file_sha256(bundle_dir / spec.file)
            if actual != spec.sha256:
                raise ChecksumMismatch(bundle_dir / spec.file, spec.sha256, actual)
    return manifest


def write_manifest(bundle_dir: str | Path, manifest: BundleManifest) -> Path:
    """Write ``manifest.json`` atomically into `bundle_dir`; returns its path."""
    return atomic_write_text(Path(bundle_dir) / MANIFEST_NAME, manifest.model_dump_json(indent=2) + "\n")


def copy_bundle_files(src_dir: str | Path, dst_dir: str | Path, files: Iterable[str]) -> None:
    """Copy the bundle-relative `files` of `src_dir` into `dst_dir`, creating their folders."""
    for file in files:
        (Path(dst_dir) / file).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(Path(src_dir) / file, Path(dst_dir) / file)


def write_bundle(
    out_dir: str | Path,
    build: Callable[[Path], BundleManifest],
    overwrite: bool = False,
) -> Path:
    """Write a whole bundle atomically.

    `build(tmp_dir)` writes the graphs and samples into the temporary sibling folder `tmp_dir` and
    returns the manifest describing them (``graph_spec`` computes the checksums). The manifest is
    written, the bundle is re-read with ``load_manifest(verify=True)``, and only then is the folder
    renamed onto `out_dir`; any error leaves an existing `out_dir` untouched. The folder and the
    manifest get modes 0755 / 0644 (temporary files are created private), so a service running
    as another user can read the bundle.
    """
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp_dir:
        manifest_path = write_manifest(tmp_dir, build(tmp_dir))
        load_manifest(tmp_dir, verify=True)
        os.chmod(manifest_path, 0o644)
        os.chmod(tmp_dir, 0o755)
    return out_dir
