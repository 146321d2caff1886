"""Session fixtures of the real pipeline, shared by the export and service tests.

Registered for the whole suite through ``pytest_plugins`` in tests/conftest.py, so each is built
once per session whichever test package asks first:

- ``pipeline_dataset``: ``larpose data synth`` + ``data index`` of 3 scenes, one train and one test
  sequence of 12 frames each, at 96x72 (a few seconds).
- ``pipeline_run``: ``larpose train all --profile smoke`` on it (apr.pt, pae.pt, rpr.pt; "shared"
  visual encoder), about ten seconds on two cores.
- ``pipeline_bundle``: ``larpose export`` of that run (apr.onnx, refine_step.onnx, 3 samples).
- ``pipeline_paper_run`` / ``pipeline_paper_bundle``: the same apr.pt and pae.pt with an RPR trained in
  "paper" mode (its own fine-tuned MS-Transformer), exported with image_encoder.onnx.
- ``pipeline_tokens_run`` / ``pipeline_tokens_bundle``: likewise with a "tokens" RPR (it attends to
  the APR's image tokens; the APR graph also outputs them).

Tests must treat these folders as read-only (copy them to tmp_path to change anything). The
fixtures need the train extra; without torch, tests that use them are skipped.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

TINY_SCENES = 3
TINY_FRAMES = 12
TINY_RESOLUTION = (96, 72)


def _smoke_profile(visual_encoder: str = "shared"):
    """The smoke profile on one torch thread: on two shared cores OpenMP's spinning makes its tiny
    steps far slower with two."""
    from training.profiles import get_profile

    profile = get_profile("smoke", num_threads=1)
    model = dataclasses.replace(profile.rpr.model, visual_encoder=visual_encoder)
    return dataclasses.replace(profile, rpr=dataclasses.replace(profile.rpr, model=model))


@pytest.fixture(scope="session")
def pipeline_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("skimage")  # the synth extra renders the textures
    from larpose.data.index import main as index_main
    from larpose.synth.plan import SynthConfig
    from larpose.synth.render import main as synth_main
    from larpose.synth.scenes import SCENES

    config = SynthConfig(
        scenes=tuple(SCENES)[:TINY_SCENES],
        train_sequences=1,
        val_sequences=0,
        test_sequences=1,
        frames_per_sequence=TINY_FRAMES,
        train_stride=1,
        width=TINY_RESOLUTION[0],
        height=TINY_RESOLUTION[1],
        workers=1,
        contact_sheets=False,
    )
    data_dir = synth_main(config, tmp_path_factory.mktemp("pipeline") / "data")
    index_main(data_dir)
    return data_dir


@pytest.fixture(scope="session")
def pipeline_run(pipeline_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from training import train_apr, train_pae, train_rpr

    run_dir = tmp_path_factory.mktemp("pipeline") / "run"
    profile = _smoke_profile("shared")
    for stage in (train_apr, train_pae, train_rpr):
        stage.main(profile, pipeline_dataset, run_dir)
    return run_dir


def _rpr_variant_run(visual_encoder: str, pipeline_run: Path, pipeline_dataset: Path,
                     tmp_path_factory: pytest.TempPathFactory) -> Path:
    """pipeline_run's apr.pt and pae.pt with an RPR trained in another visual-encoder mode."""
    pytest.importorskip("torch")
    from training import train_rpr

    run_dir = tmp_path_factory.mktemp("pipeline") / f"run-{visual_encoder}"
    run_dir.mkdir()
    for name in ("apr.pt", "pae.pt"):
        shutil.copyfile(pipeline_run / name, run_dir / name)
    train_rpr.main(_smoke_profile(visual_encoder), pipeline_dataset, run_dir)
    return run_dir


@pytest.fixture(scope="session")
def pipeline_paper_run(pipeline_run: Path, pipeline_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _rpr_variant_run("paper", pipeline_run, pipeline_dataset, tmp_path_factory)


@pytest.fixture(scope="session")
def pipeline_tokens_run(pipeline_run: Path, pipeline_dataset: Path,
                        tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _rpr_variant_run("tokens", pipeline_run, pipeline_dataset, tmp_path_factory)


@pytest.fixture(scope="session")
def pipeline_tokens_bundle(pipeline_tokens_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from export.export_bundle import main

    return main(pipeline_tokens_run, tmp_path_factory.mktemp("pipeline") / "bundle-tokens")


@pytest.fixture(scope="session")
def pipeline_bundle(pipeline_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from export.export_bundle import main

    return main(pipeline_run, tmp_path_factory.mktemp("pipeline") / "bundle")


@pytest.fixture(scope="session")
def pipeline_paper_bundle(pipeline_paper_run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    from export.export_bundle import main

    return main(pipeline_paper_run, tmp_path_factory.mktemp("pipeline") / "bundle-paper")
