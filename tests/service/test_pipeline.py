"""The onnxruntime Localizer: session options, signature checks, argument checks."""

import json
import shutil

import numpy as np
import onnxruntime as ort
import pytest
from PIL import Image

from larpose.bundle import sha256_file
from larpose.errors import BundleError
from service.pipeline import Localizer, session_options


@pytest.fixture(scope="module")
def localizer(tiny_bundle):
    return Localizer.from_bundle(tiny_bundle, threads=1)


def test_session_options():
    options = session_options(3)
    assert options.intra_op_num_threads == 3 and options.inter_op_num_threads == 1
    assert options.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    assert options.graph_optimization_level == ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"


def test_array_and_image_inputs_agree(localizer, rng):
    rgb = rng.integers(0, 256, size=(90, 120, 3), dtype=np.uint8)
    from_array = localizer.localize(rgb, iterations=2, trace=True)
    from_image = localizer.localize(Image.fromarray(rgb), iterations=2, trace=True)
    assert from_array.pose == from_image.pose and from_array.trace == from_image.trace
    assert len(from_array.trace) == 2 and from_array.trace[-1].pose == from_array.pose
    assert len(from_array.timings.refine_ms) == 2 and from_array.timings.image_encode_ms is None


def test_rejects_bad_arguments(localizer, rng):
    rgb = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"iterations must be in \[0, 5\], got 6"):
        localizer.localize(rgb, iterations=6)
    with pytest.raises(ValueError, match="unknown scene 'garden'"):
        localizer.localize(rgb, iterations=0, scene="garden")
    with pytest.raises(ValueError, match="uint8"):
        localizer.localize(rgb.astype(np.float32), iterations=0)


def test_rejects_manifest_that_disagrees_with_the_graph(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    raw = json.loads((bundle / "manifest.json").read_text())
    raw["graphs"]["apr"]["inputs"][0]["shape"] = ["batch", 3, 32, 32]
    (bundle / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(BundleError, match=r"tensor 'image' is tensor\(float\)") as info:
        Localizer.from_bundle(bundle, threads=1)
    assert info.value.path == bundle / "apr.onnx"


def test_rejects_graph_onnxruntime_cannot_load(tiny_bundle, tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    (bundle / "refine_step.onnx").write_bytes(b"not onnx")
    raw = json.loads((bundle / "manifest.json").read_text())
    raw["graphs"]["refine_step"]["sha256"] = sha256_file(bundle / "refine_step.onnx")
    (bundle / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="onnxruntime cannot load the graph") as info:
        Localizer.from_bundle(bundle, threads=1)
    assert info.value.path == bundle / "refine_step.onnx"
