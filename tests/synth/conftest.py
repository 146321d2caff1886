"""Tiny rendered datasets, built once per session (64x48 or 80x60, a few frames)."""

from pathlib import Path

import pytest

from larpose.synth.plan import SynthConfig
from larpose.synth.render import main

TINY = SynthConfig(
    scenes=("stairs", "aisle"),
    train_sequences=1,
    val_sequences=0,
    test_sequences=1,
    frames_per_sequence=3,
    train_stride=1,
    width=64,
    height=48,
    seed=0,
    workers=1,
)
"""Two scenes (not in SCENES order), one train and one test sequence of 3 frames, with noise."""

CLEAN = SynthConfig(
    scenes=("aisle",),
    train_sequences=1,
    val_sequences=0,
    test_sequences=0,
    frames_per_sequence=8,
    train_stride=1,
    width=80,
    height=60,
    seed=3,
    splits="train",
    noise_std=0.0,
    blur_sigma_px=0.0,
    vignette=0.0,
    vary_lighting=False,
    workers=1,
    contact_sheets=False,
)
"""Noise, blur, vignette and lighting changes off: colours of a surface point are view-independent."""


@pytest.fixture(scope="session")
def tiny_render(tmp_path_factory) -> Path:
    return main(TINY, out_dir=tmp_path_factory.mktemp("synth") / "tiny")


@pytest.fixture(scope="session")
def clean_dataset(tmp_path_factory) -> Path:
    return main(CLEAN, out_dir=tmp_path_factory.mktemp("synth") / "clean")
