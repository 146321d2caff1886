"""refine_unrolled chained from refine_step (export.unroll): the graph, its check, and adding it to a
bundle. Its equality with the steps one by one on real inputs is in test_parity."""

import shutil

import numpy as np
import onnx
import pytest

pytest.importorskip("onnxruntime")

from export.unroll import add_unrolled, check_inputs, check_unrolled, main, unroll_refine_step  # noqa: E402
from larpose.bundle import REFINE_UNROLLED, load_manifest  # noqa: E402
from larpose.errors import BundleError  # noqa: E402


def test_the_fused_graph_stores_each_weight_once_and_stacks_every_step(pipeline_bundle, tmp_path):
    manifest = load_manifest(pipeline_bundle)
    step = pipeline_bundle / manifest.graphs["refine_step"].file
    fused = unroll_refine_step(step, tmp_path / "fused.onnx", 4)
    single, model = onnx.load(str(step)), onnx.load(str(fused))
    assert len(model.graph.initializer) == len(single.graph.initializer) + 1  # + the step axis
    assert [i.name for i in model.graph.input] == [i.name for i in single.graph.input]
    assert [(o.name, [d.dim_param or d.dim_value for d in o.type.tensor_type.shape.dim]) for o in model.graph.output] \
        == [("refined_poses", ["batch", 4, 7]), ("rel_poses", ["batch", 4, 7])]
    # check_unrolled raises beyond its tolerance; the largest difference it returns is rounding's
    assert check_unrolled(fused, step, check_inputs(manifest.graphs["refine_step"], batch=3)) < 1e-3


def test_a_graph_that_is_not_refine_step_is_refused(pipeline_bundle, tmp_path):
    with pytest.raises(BundleError, match="is not a refine_step graph"):
        unroll_refine_step(pipeline_bundle / "apr.onnx", tmp_path / "fused.onnx", 3)
    with pytest.raises(ValueError, match="at least 2 steps"):
        unroll_refine_step(pipeline_bundle / "refine_step.onnx", tmp_path / "fused.onnx", 1)


def test_the_check_catches_a_graph_that_is_not_the_steps(pipeline_bundle, tmp_path):
    manifest = load_manifest(pipeline_bundle)
    step = pipeline_bundle / manifest.graphs["refine_step"].file
    fused = unroll_refine_step(step, tmp_path / "fused.onnx", 2)
    model = onnx.load(str(fused))
    bias = next(init for init in model.graph.initializer if onnx.numpy_helper.to_array(init).ndim == 1
                and onnx.numpy_helper.to_array(init).size >= 256)
    bias.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(bias) + np.float32(0.5), bias.name))
    onnx.save(model, str(fused))
    with pytest.raises(BundleError, match="differs from refine_step's"):
        check_unrolled(fused, step, check_inputs(manifest.graphs["refine_step"]))


def test_add_unrolled_changes_only_that_graph_and_the_id(pipeline_bundle, tmp_path, capsys):
    src = load_manifest(pipeline_bundle)
    out = tmp_path / "five"
    assert main([str(pipeline_bundle), "--out", str(out), "--steps", "5"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    five = load_manifest(out, verify=True)
    assert five.unrolled_iterations == 5 and five.bundle_id != src.bundle_id
    assert five.model_dump(exclude={"bundle_id", "graphs"}) == src.model_dump(exclude={"bundle_id", "graphs"})
    for name in ("apr", "refine_step"):
        assert five.graphs[name] == src.graphs[name]
    assert (out / "samples").is_dir() and sorted(five.files()) == sorted(src.files())
    with pytest.raises(BundleError, match="already exists"):
        add_unrolled(pipeline_bundle, out, 3)
    with pytest.raises(ValueError, match=r"need 2 <= steps \(11\) <= max_iterations \(10\)"):
        add_unrolled(pipeline_bundle, tmp_path / "eleven", 11)
    # A bundle without the graph (as bundles written before it) gets one.
    bare = tmp_path / "bare"
    shutil.copytree(pipeline_bundle, bare)
    (bare / src.graphs[REFINE_UNROLLED].file).unlink()
    from larpose.bundle import write_manifest
    write_manifest(bare, src.model_copy(update={"graphs": {k: v for k, v in src.graphs.items()
                                                           if k != REFINE_UNROLLED}}))
    assert load_manifest(add_unrolled(bare, tmp_path / "again", 3)).graphs[REFINE_UNROLLED] == \
        src.graphs[REFINE_UNROLLED]
