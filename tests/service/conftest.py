"""Service test fixtures: real ONNX bundles written by the product's exporter, and apps over them.

``tiny_bundle`` / ``tiny_paper_bundle`` are ``export.export_bundle.export_models`` of UNTRAINED,
randomly initialised (seeded) models: an MS-Transformer APR with one layer per branch and no
ImageNet weights, a PAE and a one-layer PAE-RPR ("shared", or "paper" with its own MS-Transformer),
64x64 crop, two scenes; their refine_unrolled graph chains ``UNROLLED`` = 2 refine steps. Their
poses mean nothing; the tests check schemas, consistency and errors, never accuracy. The sample
images are seeded noise with made-up ground truth; the scene map is of made-up training cameras.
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
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from larpose.data.labels_csv import LabelTable

SCENES = ["aisle", "checkout"]
CROP = 64
RESIZE_SHORTER = 72
UNROLLED = 2
"""Steps of the tiny bundles' refine_unrolled graph."""


def _export_tiny_bundle(out_dir: Path, visual_encoder: str, seed: int) -> Path:
    """``export_models`` of untrained tiny models in mode `visual_encoder` (see the module docstring)."""
    torch = pytest.importorskip("torch")
    from export.export_bundle import SampleImage, export_models
    from larpose.bundle import DatasetInfo
    from models.ms_transformer import MSTransformer, MSTransformerConfig
    from models.pae_rpr import PAERPR, PAERPRConfig
    from models.pose_autoencoder import PAEConfig, PoseAutoEncoder
    from training.transforms import ImageConfig

    torch.manual_seed(seed)
    apr_config = MSTransformerConfig.cpu(
        len(SCENES), pretrained_backbone=False, enc_layers_t=1, dec_layers_t=1, enc_layers_rot=1,
        dec_layers_rot=1, dim_feedforward=64,
    )
    pae_config = PAEConfig(num_scenes=len(SCENES))
    rpr_config = PAERPRConfig(num_layers=1, dim_feedforward=64, visual_encoder=visual_encoder)
    apr = MSTransformer(apr_config).eval()
    visual_encoder = MSTransformer(apr_config) if visual_encoder == "paper" else None
    rpr = PAERPR(rpr_config, PoseAutoEncoder(pae_config), visual_encoder).eval()

    rng = np.random.default_rng(7)
    images = out_dir.parent / f"{out_dir.name}-images"
    images.mkdir()
    samples = []
    for i, scene in enumerate(SCENES):
        path = images / f"{scene}.png"
        Image.fromarray(rng.integers(0, 256, size=(80, 96, 3), dtype=np.uint8)).save(path)
        samples.append(SampleImage(path, scene, (float(i), 0.5, 1.5), (1.0, 0.0, 0.0, 0.0)))
    n = 40 * len(SCENES)  # made-up training cameras for the scene map, facing along x with z up
    train = LabelTable(scene=np.repeat(SCENES, n // len(SCENES)), split=np.full(n, "train"),
                       seq=np.full(n, "seq-01"), img_path=np.array([f"train/{k}.png" for k in range(n)]),
                       t=rng.uniform(0, 3, (n, 3)), q=np.tile([0.5, -0.5, 0.5, -0.5], (n, 1)))
    return export_models(
        apr, rpr, out_dir, scenes=SCENES, image=ImageConfig(resize=RESIZE_SHORTER, crop=CROP, mean=(0.5,) * 3,
                                                            std=(0.5,) * 3),
        samples=samples, train_labels=train,
        training={"apr": asdict(apr_config), "pae": asdict(pae_config), "pae_rpr": asdict(rpr_config),
                  "note": "untrained, randomly initialised test models"},
        dataset=DatasetInfo(name="none", hash="untrained"), default_iterations=2, max_iterations=5,
        unroll=UNROLLED,
    )


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A "shared"-mode bundle of untrained tiny models (see the module docstring)."""
    return _export_tiny_bundle(tmp_path_factory.mktemp("bundles") / "shared", "shared", seed=0)


@pytest.fixture(scope="session")
def tiny_paper_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A "paper"-mode bundle (a separate image_encoder graph) of untrained tiny models."""
    return _export_tiny_bundle(tmp_path_factory.mktemp("bundles") / "paper", "paper", seed=1)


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


def clean_env() -> dict[str, str]:
    """This process's environment without any LARPOSE_* variable."""
    return {k: v for k, v in os.environ.items() if not k.startswith("LARPOSE_")}


@dataclass
class ServedProcess:
    """A ``larpose serve`` subprocess: where it listens; its log and exit code once it has stopped."""

    base: str
    port: int
    log: str = ""
    returncode: int | None = None


@contextmanager
def larpose_serve(bundle_dir: Path, *flags: str, ready_timeout_s: float = 90,
                  env: dict[str, str] | None = None) -> Iterator[ServedProcess]:
    """A real ``larpose serve`` subprocess on a free loopback port, until ready, stopped with SIGTERM
    (its log is in the failure message when it exits early). `flags` come after the defaults
    (``--warmup-runs 1``) and so override them; `env`: the only LARPOSE_* variables it sees."""
    port = free_port()
    served = ServedProcess(base=f"http://127.0.0.1:{port}", port=port)
    server = subprocess.Popen(
        [sys.executable, "-m", "larpose.cli", "serve", "--bundle", str(bundle_dir), "--port", str(port),
         "--warmup-runs", "1", *flags],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=clean_env() | (env or {}),
    )
    try:
        deadline = time.monotonic() + ready_timeout_s
        while True:
            if server.poll() is not None:
                pytest.fail(f"larpose serve exited with {server.returncode}:\n{server.communicate()[0]}")
            try:
                if httpx.get(f"{served.base}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"larpose serve not ready after {ready_timeout_s} s")
            time.sleep(0.2)
        yield served
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            served.log = server.communicate(timeout=30)[0]
        except subprocess.TimeoutExpired:
            server.kill()
            served.log = server.communicate()[0]
        served.returncode = server.returncode


def metric_samples(text: str) -> dict[tuple[str, tuple], float]:
    """{(sample name, sorted label items): value} of a Prometheus text exposition."""
    from prometheus_client.parser import text_string_to_metric_families

    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }
