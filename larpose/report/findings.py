"""Comparisons of our numbers with the paper's: each a ``Finding`` computed from both."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Finding:
    """One computed comparison: agrees is True/False against the paper's trend, None if informational."""

    topic: str
    text: str
    agrees: bool | None = None


def change_pct(new: float, old: float) -> float:
    return 100.0 * (new - old) / old if old else math.inf


def ours(pair: tuple[float, float]) -> str:
    return f"{pair[0]:.3f} m / {pair[1]:.2f}°"


def paper(pair: tuple[float, float]) -> str:
    return f"{pair[0]:.2f} m / {pair[1]:.2f}°"


def pct(value: float) -> str:
    return f"{value:+.1f} %"


def change_pair(new: tuple[float, float], old: tuple[float, float]) -> tuple[float, float]:
    return change_pct(new[0], old[0]), change_pct(new[1], old[1])


def changes(pair: tuple[float, float]) -> str:
    return f"{pct(pair[0])} / {pct(pair[1])}"


def _sign(value: float, tie: float = 1e-9) -> int:
    return 0 if abs(value) <= tie else (1 if value > 0 else -1)


def same_direction(ours_change: float, paper_change: float) -> bool:
    """Both lower, both higher, or the paper's tie (at its 2-decimal precision) and ours within 1 %."""
    if _sign(paper_change) == 0:
        return abs(ours_change) <= 1.0
    return _sign(ours_change) == _sign(paper_change)


def both_directions(ours_change: tuple[float, float], paper_change: tuple[float, float]) -> bool:
    return all(same_direction(a, b) for a, b in zip(ours_change, paper_change))
