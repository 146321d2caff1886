"""scripts/build-default-bundle on the smoke-trained pipeline fixtures.

The session's dataset, run and float32 bundle are copied into WORK first, so the script keeps them
(rendering, training and the export are resumable steps) and runs its own quantization, the
test-split comparison, the size check and the install. The full path from nothing (with
PROFILE=smoke on tiny data) is the command in the script's header.
"""

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

from larpose.bundle import load_manifest  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "build-default-bundle"


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _run(work: Path, out: Path, **env: str) -> subprocess.CompletedProcess:
    environ = dict(os.environ, PROFILE="smoke", WORK=str(work), OUT=str(out), PYTHON=sys.executable, **env)
    return subprocess.run([str(SCRIPT)], cwd=ROOT, env=environ, capture_output=True, text=True, timeout=600)


def test_builds_checks_and_installs_the_int8_bundle(tmp_path, pipeline_dataset, pipeline_run, pipeline_bundle):
    work = tmp_path / "work"
    shutil.copytree(pipeline_dataset, work / "data")
    shutil.copytree(pipeline_run, work / "run")
    shutil.copytree(pipeline_bundle, work / "bundle-fp32")  # copytree keeps mtimes: newer than the run
    out = shutil.copytree(pipeline_bundle, tmp_path / "installed")  # an older bundle in place
    before = _digest(out)

    done = _run(work, out, MAX_MB="1", QUANTIZE="none", TRANSLATION_GAIN="1")
    assert done.returncode == 1, done.stderr
    assert "over MAX_MB=1 MB" in done.stderr
    assert _digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["installed", "work"]  # no staged copy left

    done = _run(work, out, TRANSLATION_GAIN="1")  # the fixture bundle's gain, so it is kept
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == str(out)
    assert "1. data synth: " in done.stderr and "kept" in done.stderr  # the fixtures were reused
    assert "4. export: " in done.stderr and "TRANSLATION_GAIN=1, kept" in done.stderr
    fp32, installed = load_manifest(work / "bundle-fp32"), load_manifest(out, verify=True)
    assert installed.quantized is True
    assert _digest(out) == _digest(work / "bundle-int8")
    assert installed.scenes == fp32.scenes

    figures = json.loads((work / "accuracy.json").read_text())
    frames = len((pipeline_dataset / "labels" / "test.csv").read_text().splitlines()) - 1
    assert figures["bundle"]["frames"] == figures["compare"]["frames"] == frames
    assert (figures["bundle"]["bundle"]["quantized"], figures["compare"]["bundle"]["quantized"]) == (False, True)
    # step 4 added reference views: the answered pose after matching is a method of its own
    assert set(figures["deviation"]) == {"apr", "refined_1", "refined_2", "refined_3", "matched",
                                         "same_scene_fraction"}
    assert installed.reference_views is not None
    # Each manifest carries its own bundle's figures (--record), the int8 one its int8 figures.
    assert fp32.metrics["methods"] == figures["bundle"]["methods"] and "(float32," in fp32.metrics["source"]
    assert installed.metrics["methods"] == figures["compare"]["methods"] and "(int8," in installed.metrics["source"]
    # The float32 bundle under onnxruntime scores what the run's torch evaluation measured.
    torch_test = json.loads((work / "run" / "rpr_metrics.json").read_text())["test"]
    for method in ("apr", "refined_3"):
        onnx_mom = figures["bundle"]["methods"][method]["mean_of_medians"]
        torch_mom = torch_test[method]["mean_of_medians"]
        assert onnx_mom["position_m"] == pytest.approx(torch_mom["position_m"], abs=1e-3)
        assert onnx_mom["orientation_deg"] == pytest.approx(torch_mom["orientation_deg"], abs=1e-2)

    # The default gain, 0, is not the kept bundle's: it is exported again, its steps keeping the APR's position.
    done = _run(work, out)
    assert done.returncode == 0, done.stderr
    assert f"4. export {work / 'run'} -> {work / 'bundle-fp32'}" in done.stderr
    installed = load_manifest(out, verify=True)
    assert installed.training["rpr"]["translation_gain"] == 0.0
    methods = json.loads((work / "accuracy.json").read_text())["bundle"]["methods"]
    assert installed.default_iterations == 1
    assert methods["refined_1"]["mean_of_medians"]["position_m"] == pytest.approx(
        methods["apr"]["mean_of_medians"]["position_m"], abs=1e-6)


def test_rejects_an_unknown_quantization(tmp_path):
    done = _run(tmp_path / "work", tmp_path / "out", QUANTIZE="int4")
    assert done.returncode == 2
    assert "QUANTIZE must be int8 or none" in done.stderr
    assert not (tmp_path / "work").exists()


@pytest.mark.parametrize("extra", ["16", "16@", "0@21", "16@21 x@3"])
def test_rejects_a_malformed_set_of_extra_walks(tmp_path, extra):
    done = _run(tmp_path / "work", tmp_path / "out", EXTRA=extra)
    assert done.returncode == 2
    assert "EXTRA takes WALKS@SEED sets" in done.stderr
    assert not (tmp_path / "work").exists()
