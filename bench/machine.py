"""The machine and software a benchmark ran on, for the report (no torch import)."""

from __future__ import annotations

import importlib.metadata
import os
import platform
from typing import Any

import psutil

from larpose.provenance import cpu_model


def package_version(name: str) -> str | None:
    """Installed version of a distribution, None when it is not installed (nothing is imported)."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def load_average() -> dict[str, float]:
    """Runnable processes averaged over 1, 5 and 15 minutes: other work sharing the cores."""
    load_1m, load_5m, load_15m = os.getloadavg()
    return {"1m": load_1m, "5m": load_5m, "15m": load_15m}


def describe_machine() -> dict[str, Any]:
    """CPU, cores, memory, OS, load and the versions that decide the figures."""
    return {
        "cpu_model": cpu_model(),
        "logical_cores": os.cpu_count(),
        "physical_cores": psutil.cpu_count(logical=False),
        "memory_bytes": psutil.virtual_memory().total,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": {name: package_version(name) for name in
                     ("larpose", "onnxruntime", "torch", "numpy", "pillow", "fastapi", "uvicorn", "httpx")},
        "load_average": load_average(),
    }
