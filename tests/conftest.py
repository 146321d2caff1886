"""Shared test settings: tolerances per dtype live here, in one place."""

import numpy as np
import pytest

# Session fixtures of the real pipeline (tiny dataset, smoke-trained run, exported bundles).
pytest_plugins = ("tests.fixtures_pipeline",)

ATOL = {np.float32: 1e-5, np.float64: 1e-10}


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
