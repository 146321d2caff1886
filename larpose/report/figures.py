"""The report's figures (matplotlib): data efficiency and the per-scene error CDFs, in OUT/figures/."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from larpose.fsio import atomic_write_bytes
from larpose.metrics import cdf
from larpose.report.results import APR_METHOD, FIGURES_DIR

CDF_LIMITS = (0.3, 20.0)
"""The paper truncates its CDFs at 0.3 m and 20 degrees."""


def data_efficiency_figure(data: dict[float, dict[str, list]], out_dir: Path) -> str:
    """figures/data_efficiency.png: mean of medians vs training fraction, ours and the paper's."""
    fig = Figure(figsize=(9, 3.6))
    fractions = sorted(data)
    for i, (what, unit) in enumerate((("position", "m"), ("orientation", "deg"))):
        ax = fig.add_subplot(1, 2, i + 1)
        for key, label, style in (("apr", "APR (ours)", "o-"), ("refined", "refined (ours)", "s--")):
            values = [[pair[i] for pair in data[f][key]] for f in fractions]
            means = [np.mean(v) for v in values]
            stds = [np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in values]
            ax.errorbar([100 * f for f in fractions], means, yerr=stds, fmt=style, capsize=3, label=label)
        ax.set_xlabel("training frames (%)")
        ax.set_ylabel(f"mean of median {what} error ({unit})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Data efficiency (ours, rendered benchmark)")
    fig.tight_layout()
    return _save(fig, out_dir, "data_efficiency.png")


def _save(fig: Figure, out_dir: Path, name: str) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    atomic_write_bytes(out_dir / FIGURES_DIR / name, buffer.getvalue())
    return f"{FIGURES_DIR}/{name}"


def read_frame_errors(path: Path, methods: Sequence[str]) -> dict[str, np.ndarray]:
    """{"scene": (N,) str, "<method>_position_error_m": (N,), ...} from an eval frames CSV."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out: dict[str, np.ndarray] = {"scene": np.array([r["scene"] for r in rows])}
    for m in methods:
        for suffix in ("position_error_m", "orientation_error_deg"):
            out[f"{m}_{suffix}"] = np.array([float(r[f"{m}_{suffix}"]) for r in rows])
    return out


def nice_ceiling(value: float) -> float:
    """The smallest 1, 2, ..., 9 times a power of ten that is >= value (> 0)."""
    exponent = math.floor(math.log10(value))
    return float(f"{math.ceil(round(value / 10.0 ** exponent, 9))}e{exponent}")


def scale_limits(errors: dict[str, np.ndarray]) -> tuple[float, float]:
    """CDF limits (m, deg) at the APR's 90th-percentile errors over all frames, rounded up (an
    orientation error is at most 180 degrees)."""
    limits = []
    for suffix, fallback, cap in (("position_error_m", CDF_LIMITS[0], math.inf),
                                  ("orientation_error_deg", CDF_LIMITS[1], 180.0)):
        finite = errors[f"{APR_METHOD}_{suffix}"][np.isfinite(errors[f"{APR_METHOD}_{suffix}"])]
        p90 = float(np.percentile(finite, 90)) if finite.size else 0.0
        limits.append(min(nice_ceiling(p90), cap) if p90 > 0 else fallback)
    return limits[0], limits[1]


def cdf_figure(errors: dict[str, np.ndarray], scenes: Sequence[str], method: str, out_dir: Path,
               limits: tuple[float, float], name: str) -> str:
    """figures/<name>: one row per scene, position (left) and orientation (right) CDFs up to
    `limits` (m, deg)."""
    fig = Figure(figsize=(8, 2.2 * len(scenes)))
    for row, scene in enumerate(scenes):
        mask = errors["scene"] == scene
        for col, (suffix, upper, unit) in enumerate((("position_error_m", limits[0], "m"),
                                                     ("orientation_error_deg", limits[1], "deg"))):
            ax = fig.add_subplot(len(scenes), 2, 2 * row + col + 1)
            for shown, label, style in ((APR_METHOD, "APR", "r-"), (method, "refined", "k--")):
                x, y = cdf(errors[f"{shown}_{suffix}"][mask], upper)
                ax.plot(x, y, style, label=label)
            ax.set_xlim(0, upper)
            ax.set_ylim(0, 1)
            ax.set_title(f"{scene}: {suffix.split('_')[0]} ({unit})", fontsize=9)
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _save(fig, out_dir, name)
