"""The result files of ``larpose reproduce`` as the report reads them (their layout under OUT is
defined here and written by training.reproduce and training.runtime)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from larpose.fsio import read_json

FIGURES_DIR = "figures"
RUNS_DIR = "runs"
RESULTS_NAME = "results.json"
INVOCATIONS_NAME = "invocations.json"
RUNTIME_NAME = "runtime.json"
APR_METHOD = "apr"


@dataclass(frozen=True)
class Results:
    """Everything the report reads. runs: experiment name -> results.json, in experiment order."""

    out_dir: Path
    runs: dict[str, dict]
    invocations: list[dict]
    runtime: dict | None

    def rows(self, section: str) -> list[tuple[str, dict]]:
        """(row label, results) of the runs filling `section`, in run order."""
        return [(label, r) for r in self.runs.values() for s, label in r["experiment"]["rows"] if s == section]

    def row(self, section: str, label: str) -> dict | None:
        return next((r for lab, r in self.rows(section) if lab == label), None)


def load_results(out_dir: str | Path) -> Results:
    out_dir = Path(out_dir)
    runs_dir = out_dir / RUNS_DIR
    runs = {}
    for path in sorted(runs_dir.glob(f"*/{RESULTS_NAME}")) if runs_dir.is_dir() else []:
        result = read_json(path)
        runs[result["experiment"]["name"]] = result
    order = [e for inv in (read_json(runs_dir / INVOCATIONS_NAME) if (runs_dir / INVOCATIONS_NAME).is_file() else [])
             for e in inv["experiments"]]
    ranked = sorted(runs, key=lambda n: (order.index(n) if n in order else len(order), n))
    invocations = read_json(runs_dir / INVOCATIONS_NAME) if (runs_dir / INVOCATIONS_NAME).is_file() else []
    runtime = read_json(out_dir / RUNTIME_NAME) if (out_dir / RUNTIME_NAME).is_file() else None
    return Results(out_dir, {n: runs[n] for n in ranked}, invocations, runtime)


def refined_method(result: dict) -> str:
    return f"refined_{result['eval']['iterations']}"


def mean_of_medians(result: dict, method: str) -> tuple[float, float]:
    m = result["eval"]["methods"][method]["mean_of_medians"]
    return m["position_m"], m["orientation_deg"]


def baseline_headline(result: dict, method: str) -> tuple[float, float]:
    m = result["baselines"][method]["mean_of_medians"]
    return m["position_m"], m["orientation_deg"]
