"""Service test fixtures: real ONNX bundles exported from the project's models, and apps over them.

``tiny_bundle`` / ``tiny_paper_bundle`` export UNTRAINED, randomly initialised (seeded) models: an
MS-Transformer APR with one layer per branch and no ImageNet weights, a PAE and a one-layer PAE-RPR
(refine_step, and refine_unrolled chaining two of its steps), 64x64 crop, two scenes, with ``torch.onnx.export(dynamo=True)`` into single-file graphs, and write
them with ``larpose.bundle.write_bundle`` exactly as the bundle contract describes (the "paper"
bundle reuses the shared one's apr and refine_step graphs and adds an exported image_encoder). Their poses mean
nothing; the tests check schemas, consistency and errors, never accuracy. The sample images are
seeded noise with made-up ground truth; the scene map is of made-up training cameras.
"""

from __future__ import annotations

import io
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from larpose.bundle import (
    POSE_CONVENTION,
    REFINE_UNROLLED,
    BundleManifest,
    GraphSpec,
    Preprocess,
    Sample,
    TensorSpec,
    bundle_id_for,
    graph_spec,
    load_manifest,
    write_bundle,
)
from larpose.data.labels_csv import LabelTable
from larpose.scene_map import build_scene_map, write_scene_map

SCENES = ["aisle", "checkout"]
CROP = 64
RESIZE_SHORTER = 72
OPSET = 18
LATENT = 256
UNROLLED = 2
"""Steps of the tiny bundles' refine_unrolled graph."""


def _f32(name: str, *shape: int | str) -> TensorSpec:
    return TensorSpec(name=name, dtype="float32", shape=list(shape))


def _tiny_apr_config():
    from models.ms_transformer import MSTransformerConfig

    return MSTransformerConfig.cpu(
        len(SCENES), pretrained_backbone=False, enc_layers_t=1, dec_layers_t=1, enc_layers_rot=1, dec_layers_rot=1,
        dim_feedforward=64,
    )


def _export_graph(module, args: tuple, dynamic: dict, inputs: list[TensorSpec], outputs: list[TensorSpec],
                  bundle_dir: Path, name: str) -> GraphSpec:
    """``torch.onnx.export(dynamo=True)`` of `module` (in eval mode) into ``bundle_dir/<name>.onnx``."""
    torch = pytest.importorskip("torch")
    file = f"{name}.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        # The exporter's own notices (one dynamic "batch" name shared by several inputs; a
        # pytree deprecation raised from copyreg) are not about these models.
        warnings.filterwarnings("ignore", message="# The axis name", category=UserWarning)
        warnings.filterwarnings("ignore", message=".*LeafSpec", category=FutureWarning)
        torch.onnx.export(
            module.eval(), args, bundle_dir / file, dynamo=True, external_data=False, opset_version=OPSET,
            input_names=[t.name for t in inputs], output_names=[t.name for t in outputs],
            dynamic_shapes=dynamic, verbose=False,
        )
    return graph_spec(bundle_dir, file, inputs, outputs)


def _export_shared_bundle(out_dir: Path) -> Path:
    torch = pytest.importorskip("torch")
    from torch import nn

    from export.unroll import write_unrolled
    from models import pose_torch
    from models.ms_transformer import MSTransformer
    from models.pae_rpr import PAERPR, PAERPRConfig
    from models.pose_autoencoder import PAEConfig

    torch.manual_seed(0)
    s = len(SCENES)
    apr_config = _tiny_apr_config()
    pae_config = PAEConfig(num_scenes=s)
    rpr_config = PAERPRConfig(num_layers=1, dim_feedforward=64, visual_encoder="shared")
    apr = MSTransformer(apr_config)
    rpr = PAERPR.build(rpr_config, pae_config)

    class AprGraph(nn.Module):
        def __init__(self):
            super().__init__()
            self.apr = apr

        def forward(self, image):
            latents = self.apr.encode(image)
            t, q = pose_torch.split_pose(self.apr.pose_all(latents))
            return latents.scene_logp, pose_torch.join_pose(t, pose_torch.normalize_quat(q)), \
                latents.latent_x_all, latents.latent_q_all

    class RefineGraph(nn.Module):
        def __init__(self):
            super().__init__()
            self.rpr = rpr

        def forward(self, latent_x, latent_q, pose, scene):
            return self.rpr.refine_step_with_relative(latent_x, latent_q, pose, scene)

    batch = torch.export.Dim("batch", min=1, max=64)

    def build(tmp: Path) -> BundleManifest:
        graphs = {
            "apr": _export_graph(
                AprGraph(), (torch.randn(2, 3, CROP, CROP),), {"image": {0: batch}},
                [_f32("image", "batch", 3, CROP, CROP)],
                [_f32("scene_logp", "batch", s), _f32("pose_all", "batch", s, 7),
                 _f32("latent_x_all", "batch", s, LATENT), _f32("latent_q_all", "batch", s, LATENT)],
                tmp, "apr",
            ),
            "refine_step": _export_graph(
                RefineGraph(), (torch.randn(2, LATENT), torch.randn(2, LATENT), torch.randn(2, 7), torch.tensor([0, 1])),
                {"latent_x": {0: batch}, "latent_q": {0: batch}, "pose": {0: batch}, "scene": {0: batch}},
                [_f32("latent_x", "batch", LATENT), _f32("latent_q", "batch", LATENT), _f32("pose", "batch", 7),
                 TensorSpec(name="scene", dtype="int64", shape=["batch"])],
                [_f32("refined_pose", "batch", 7), _f32("rel_pose", "batch", 7)],
                tmp, "refine_step",
            ),
        }
        graphs[REFINE_UNROLLED] = write_unrolled(tmp, graphs["refine_step"], UNROLLED)
        rng = np.random.default_rng(7)
        (tmp / "samples").mkdir()
        samples = []
        for i, scene in enumerate(SCENES):
            file = f"samples/{scene}-000.png"
            Image.fromarray(rng.integers(0, 256, size=(80, 96, 3), dtype=np.uint8)).save(tmp / file)
            samples.append(Sample(file=file, scene=scene, t=(float(i), 0.5, 1.5), q=(1.0, 0.0, 0.0, 0.0)))
        n = 40  # made-up training cameras for the scene map, facing along x with z up
        train = LabelTable(scene=np.repeat(SCENES, n), split=np.full(n * len(SCENES), "train"),
                           seq=np.full(n * len(SCENES), "seq-01"),
                           img_path=np.array([f"train/{k}.png" for k in range(n * len(SCENES))]),
                           t=rng.uniform(0, 3, (n * len(SCENES), 3)),
                           q=np.tile([0.5, -0.5, 0.5, -0.5], (n * len(SCENES), 1)))
        return BundleManifest(
            bundle_id=bundle_id_for(graphs),
            created_utc="2026-01-01T00:00:00Z",
            scenes=SCENES,
            visual_encoder="shared",
            preprocess=Preprocess(resize_shorter=RESIZE_SHORTER, crop_size=CROP, mean=(0.5, 0.5, 0.5),
                                  std=(0.5, 0.5, 0.5)),
            graphs=graphs,
            opset=OPSET,
            default_iterations=2,
            max_iterations=5,
            pose_convention=POSE_CONVENTION,
            training={"apr": asdict(apr_config), "pae": asdict(pae_config), "pae_rpr": asdict(rpr_config),
                      "note": "untrained, randomly initialised test models"},
            dataset={"name": "none", "hash": "untrained"},
            versions={"torch": torch.__version__},
            samples=samples,
            scene_map=write_scene_map(tmp, build_scene_map(train, SCENES)),
        )

    return write_bundle(out_dir, build)


def _export_paper_bundle(shared_dir: Path, out_dir: Path) -> Path:
    """The shared bundle's apr and refine_step graphs plus an exported image_encoder: an
    MS-Transformer initialised like the APR (as the paper's RPR encoder is), unrelated weights."""
    torch = pytest.importorskip("torch")
    from torch import nn

    from models.ms_transformer import MSTransformer

    shared = load_manifest(shared_dir)
    torch.manual_seed(1)
    encoder = MSTransformer(_tiny_apr_config())

    class ImageEncoderGraph(nn.Module):
        def __init__(self):
            super().__init__()
            self.encoder = encoder

        def forward(self, image):
            latents = self.encoder.encode(image)
            return latents.latent_x_all, latents.latent_q_all

    s = len(SCENES)

    def build(tmp: Path) -> BundleManifest:
        for file in shared.files():
            (tmp / file).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shared_dir / file, tmp / file)
        graphs = dict(shared.graphs)
        graphs["image_encoder"] = _export_graph(
            ImageEncoderGraph(), (torch.randn(2, 3, CROP, CROP),),
            {"image": {0: torch.export.Dim("batch", min=1, max=64)}}, [_f32("image", "batch", 3, CROP, CROP)],
            [_f32("latent_x_all", "batch", s, LATENT), _f32("latent_q_all", "batch", s, LATENT)], tmp, "image_encoder",
        )
        return shared.model_copy(update={"visual_encoder": "paper", "graphs": graphs,
                                         "bundle_id": bundle_id_for(graphs)})

    return write_bundle(out_dir, build)


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A "shared"-mode bundle of untrained tiny models (see the module docstring)."""
    return _export_shared_bundle(tmp_path_factory.mktemp("bundles") / "shared")


@pytest.fixture(scope="session")
def tiny_paper_bundle(tiny_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A "paper"-mode bundle (a separate image_encoder graph) of untrained tiny models."""
    return _export_paper_bundle(tiny_bundle, tmp_path_factory.mktemp("bundles") / "paper")


def copy_bundle(bundle_dir: Path, out_dir: Path, *, scene_map: bool = True, **manifest_updates: Any) -> Path:
    """A copy of a bundle, optionally without its scene map or with manifest fields replaced."""
    from larpose.bundle import load_manifest, write_manifest

    shutil.copytree(bundle_dir, out_dir)
    manifest = load_manifest(out_dir)
    if not scene_map and manifest.scene_map is not None:
        (out_dir / manifest.scene_map.file).unlink()
        manifest_updates["scene_map"] = None
    if manifest_updates:
        write_manifest(out_dir, manifest.model_copy(update=manifest_updates))
    return out_dir


def encode_image(array_hw3: np.ndarray, fmt: str = "PNG", **save_args) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array_hw3).save(buffer, format=fmt, **save_args)
    return buffer.getvalue()


@pytest.fixture(scope="session")
def sample_png() -> bytes:
    """A 96x80 seeded-noise RGB PNG."""
    rng = np.random.default_rng(3)
    return encode_image(rng.integers(0, 256, size=(80, 96, 3), dtype=np.uint8))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="session")
def anyio_backend() -> str:
    return "asyncio"


@dataclass
class RunningApp:
    """An app from ``create_app`` after its lifespan started: an httpx client and the lifespan state."""

    client: httpx.AsyncClient
    service: Any  # service.state.ServiceState


@asynccontextmanager
async def running_app(settings: Any) -> AsyncIterator[RunningApp]:
    """Start ``create_app(settings)``'s real lifespan and serve it in process through httpx.

    Each request's scope gets a copy of the lifespan state, as uvicorn does.
    """
    from service.app import create_app

    app = create_app(settings)
    async with app.router.lifespan_context(app) as state:

        async def with_state(scope, receive, send):
            await app({**scope, "state": dict(state)}, receive, send)

        transport = httpx.ASGITransport(app=with_state)
        async with httpx.AsyncClient(transport=transport, base_url="http://127.0.0.1") as client:
            yield RunningApp(client, state["service"])


def make_settings(bundle_dir: Path, **overrides: Any) -> Any:
    """Settings for in-process apps: one thread, small limits so bad inputs stay cheap."""
    from service.settings import Settings

    values = {"bundle_dir": bundle_dir, "threads": 1, "max_image_pixels": 1_000_000, "max_body_bytes": 300_000,
              "warmup_runs": 1, "inference_concurrency": 1, "max_queued": 1, "benchmark_max_repeats": 10}
    return Settings(**{**values, **overrides})


@pytest.fixture(scope="session")
async def shared_app(tiny_bundle: Path) -> AsyncIterator[RunningApp]:
    """The app over the "shared" tiny bundle, started once for the session."""
    async with running_app(make_settings(tiny_bundle)) as running:
        yield running


@contextmanager
def larpose_serve(bundle_dir: Path, *flags: str, ready_timeout_s: float = 90,
                  env: dict[str, str] | None = None) -> Iterator[str]:
    """A real ``larpose serve`` subprocess on a free loopback port, until ready; yields its base URL
    and stops it with SIGTERM (its log is in the failure message when it exits early). `env`: the
    only LARPOSE_* variables it sees."""
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("LARPOSE_")} | (env or {})
    server = subprocess.Popen(
        [sys.executable, "-m", "larpose.cli", "serve", "--bundle", str(bundle_dir), "--port", str(port),
         "--warmup-runs", "1", *flags],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
    )
    try:
        deadline = time.monotonic() + ready_timeout_s
        while True:
            if server.poll() is not None:
                pytest.fail(f"larpose serve exited with {server.returncode}:\n{server.communicate()[0]}")
            try:
                if httpx.get(f"{base}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"larpose serve not ready after {ready_timeout_s} s")
            time.sleep(0.2)
        yield base
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.communicate()


def metric_samples(text: str) -> dict[tuple[str, tuple], float]:
    """{(sample name, sorted label items): value} of a Prometheus text exposition."""
    from prometheus_client.parser import text_string_to_metric_families

    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }
