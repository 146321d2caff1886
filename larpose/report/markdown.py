"""Markdown pieces shared by the reproduction report and the benchmark report (bench.report).

Sizes are reported in MB = 10^6 bytes, everywhere (``megabytes``).
"""

from __future__ import annotations

from collections.abc import Sequence

MB = 1_000_000
"""Bytes per MB: the one size unit of the reports."""


def megabytes(n_bytes: float) -> float:
    return n_bytes / MB


def seconds(value: float | None) -> str:
    if value is None:
        return "-"
    if value >= 3600:
        return f"{value / 3600:.1f} h"
    if value >= 60:
        return f"{value / 60:.1f} min"
    return f"{value:.1f} s"


def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
