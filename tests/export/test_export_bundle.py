"""`larpose export`: the manifest describes the run, checksums guard the graphs, writes are atomic,
both visual-encoder modes export, and the int8 bundle loads and runs."""

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

from export.export_bundle import OPSET, main  # noqa: E402
from export import quantize  # noqa: E402
from export.quantize import quantize_bundle, unsigned_weights_bundle  # noqa: E402
from larpose.bundle import BundleManifest, bundle_id_for, load_manifest  # noqa: E402
from larpose.provenance import dataset_labels_hash, file_sha256  # noqa: E402
from larpose.data.index import load_split  # noqa: E402
from larpose.data.scene_list import SceneList  # noqa: E402
from larpose.errors import BundleError, CheckpointError, ChecksumMismatch, DatasetFormatError  # noqa: E402
from larpose.metrics import pose_errors  # noqa: E402
from larpose.scene_map import build_scene_map, load_scene_map  # noqa: E402
from service.pipeline import Localizer  # noqa: E402
from training.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from training.profiles import get_profile  # noqa: E402
from training.transforms import load_rgb  # noqa: E402


def _json(value):
    """Value as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(value))


def _tree_digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _sample_row(test, sample) -> int:
    (row,) = np.flatnonzero((test.t == np.array(sample.t)).all(-1))
    return int(row)


def test_manifest_describes_the_run(pipeline_bundle, pipeline_run, pipeline_dataset):
    manifest = load_manifest(pipeline_bundle, verify=True)
    image = get_profile("smoke").image
    scenes = list(SceneList.for_dataset(pipeline_dataset).names)

    assert manifest.scenes == scenes
    assert manifest.visual_encoder == "shared"
    assert set(manifest.graphs) == {"apr", "refine_step", "refine_unrolled"} and manifest.unrolled_iterations == 3
    assert (manifest.preprocess.resize_shorter, manifest.preprocess.crop_size) == (image.resize, image.crop)
    assert manifest.preprocess.mean == image.mean and manifest.preprocess.std == image.std
    assert (manifest.opset, manifest.default_iterations, manifest.max_iterations) == (OPSET, 3, 10)
    assert manifest.quantized is False
    assert manifest.dataset.hash == dataset_labels_hash(pipeline_dataset)
    assert manifest.bundle_id == bundle_id_for(manifest.graphs)

    s, crop = len(scenes), image.crop
    apr, refine = manifest.graphs["apr"], manifest.graphs["refine_step"]
    assert [(t.name, t.dtype, t.shape) for t in apr.inputs] == [("image", "float32", ["batch", 3, crop, crop])]
    assert [(t.name, t.shape) for t in apr.outputs] == [
        ("scene_logp", ["batch", s]), ("pose_all", ["batch", s, 7]),
        ("latent_x_all", ["batch", s, 256]), ("latent_q_all", ["batch", s, 256])]
    assert [(t.name, t.dtype, t.shape) for t in refine.inputs] == [
        ("latent_x", "float32", ["batch", 256]), ("latent_q", "float32", ["batch", 256]),
        ("pose", "float32", ["batch", 7]), ("scene", "int64", ["batch"])]
    assert [(t.name, t.shape) for t in refine.outputs] == [("refined_pose", ["batch", 7]), ("rel_pose", ["batch", 7])]
    for spec in manifest.graphs.values():
        assert spec.data_files == []  # weights inside the .onnx
        assert spec.sha256 == file_sha256(pipeline_bundle / spec.file)
        model = onnx.load(str(pipeline_bundle / spec.file))
        assert {o.domain: o.version for o in model.opset_import}[""] == OPSET
    for name in ("refine_step", "refine_unrolled"):
        ops = {node.op_type for node in onnx.load(str(pipeline_bundle / manifest.graphs[name].file)).graph.node}
        assert "Gelu" in ops and "Erf" not in ops, (name, sorted(ops))  # opset 20's one node, not the erf form

    for stage, file in (("apr", "apr.pt"), ("pae", "pae.pt"), ("rpr", "rpr.pt")):
        ckpt = load_checkpoint(pipeline_run / file)
        assert manifest.training[stage]["model_config"] == _json(ckpt["model_config"])
        assert manifest.training[stage]["train_config"] == _json(ckpt["train_config"])
    assert manifest.metrics["methods"] == _json(load_checkpoint(pipeline_run / "rpr.pt")["metrics"]["test"])
    assert set(manifest.metrics["methods"]) == {"apr", "refined_1", "refined_2", "refined_3"}

    test = load_split(pipeline_dataset, "test")
    assert [sample.scene for sample in manifest.samples] == scenes  # one per scene, in id order
    for sample in manifest.samples:
        row = _sample_row(test, sample)
        assert test.scene[row] == sample.scene
        np.testing.assert_array_equal(sample.q, test.q[row])
        assert (pipeline_bundle / sample.file).read_bytes() == (pipeline_dataset / test.img_path[row]).read_bytes()
    train = load_split(pipeline_dataset, "train")
    scene_map = load_scene_map(pipeline_bundle, manifest.scene_map)
    assert scene_map == build_scene_map(train, scenes)  # written from the training split
    for name, plan in scene_map.scenes.items():
        assert plan.frames == int((train.scene == name).sum())


def test_translation_gain_is_baked_into_the_refine_graphs(pipeline_bundle, pipeline_run, tmp_path):
    kept = main(pipeline_run, tmp_path / "kept", translation_gain=0.0)
    manifest = load_manifest(kept, verify=True)
    assert manifest.training["rpr"]["translation_gain"] == 0.0 and manifest.translation_gain == 0.0
    assert manifest.metrics is None  # rpr.pt's figures are of gain-1 steps
    assert load_manifest(pipeline_bundle).translation_gain == 1.0
    full, kept = (Localizer.from_bundle(b, threads=1) for b in (pipeline_bundle, kept))
    for sample in manifest.samples[:2]:
        image = load_rgb(tmp_path / "kept" / sample.file)
        want, got = full.localize(image, iterations=3), kept.localize(image, iterations=3)
        np.testing.assert_allclose(got.pose.position_m, got.apr_pose.position_m, atol=1e-5)
        np.testing.assert_allclose(got.apr_pose.position_m, want.apr_pose.position_m, atol=1e-5)
        assert np.abs(np.subtract(want.pose.position_m, want.apr_pose.position_m)).max() > 1e-4


def test_manifest_round_trips_through_json(pipeline_bundle):
    manifest = load_manifest(pipeline_bundle)
    text = (pipeline_bundle / "manifest.json").read_text()
    assert BundleManifest.model_validate_json(text) == manifest
    assert BundleManifest.model_validate_json(manifest.model_dump_json()) == manifest


def test_flipped_byte_in_a_graph_raises_checksum_mismatch(pipeline_bundle, tmp_path):
    bundle = shutil.copytree(pipeline_bundle, tmp_path / "bundle")
    graph = bundle / "refine_step.onnx"
    data = bytearray(graph.read_bytes())
    data[len(data) // 2] ^= 0x01
    graph.write_bytes(bytes(data))
    load_manifest(bundle, verify=False)  # the manifest itself is still valid
    with pytest.raises(ChecksumMismatch) as info:
        load_manifest(bundle, verify=True)
    assert info.value.path == graph


def test_failing_export_leaves_the_existing_bundle_untouched(pipeline_bundle, pipeline_run, pipeline_dataset, tmp_path):
    out = shutil.copytree(pipeline_bundle, tmp_path / "bundle")
    before = _tree_digest(out)
    # Same labels (same dataset hash), but the last sample's image is gone: the export fails
    # while it fills its temporary folder.
    data = shutil.copytree(pipeline_dataset, tmp_path / "data")
    test = load_split(data, "test")
    missing = data / test.img_path[_sample_row(test, load_manifest(out).samples[-1])]
    missing.unlink()
    with pytest.raises(DatasetFormatError) as info:
        main(pipeline_run, out, data_dir=data, overwrite=True)
    assert info.value.path == missing
    assert _tree_digest(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle", "data"]  # no temporary sibling left


def test_refuses_to_replace_a_bundle_without_overwrite(pipeline_bundle, pipeline_run):
    before = _tree_digest(pipeline_bundle)
    with pytest.raises(BundleError, match="already exists"):
        main(pipeline_run, pipeline_bundle)
    assert _tree_digest(pipeline_bundle) == before


def test_rejects_an_rpr_trained_on_another_apr(pipeline_run, tmp_path):
    run = shutil.copytree(pipeline_run, tmp_path / "run", ignore=shutil.ignore_patterns("cache", "pairs"))
    apr = load_checkpoint(run / "apr.pt")
    save_checkpoint(run / "apr.pt", dict(apr, step=apr["step"] + 1))
    with pytest.raises(CheckpointError) as info:
        main(run, tmp_path / "bundle")
    assert info.value.path == run / "rpr.pt"
    assert not (tmp_path / "bundle").exists()


def test_a_missing_dataset_folder_is_named(pipeline_run, tmp_path):
    with pytest.raises(DatasetFormatError) as info:
        main(pipeline_run, tmp_path / "bundle", data_dir=tmp_path / "moved")
    assert info.value.path == tmp_path / "moved"
    assert not (tmp_path / "bundle").exists()


def test_paper_mode_exports_its_own_image_encoder(pipeline_paper_bundle, pipeline_bundle):
    import onnxruntime as ort

    paper = load_manifest(pipeline_paper_bundle)
    assert paper.visual_encoder == "paper"
    assert set(paper.graphs) == {"apr", "image_encoder", "refine_step", "refine_unrolled"}
    encoder = paper.graphs["image_encoder"]
    assert [t.name for t in encoder.inputs] == ["image"]
    assert [(t.name, t.shape) for t in encoder.outputs] == [
        ("latent_x_all", ["batch", len(paper.scenes), 256]), ("latent_q_all", ["batch", len(paper.scenes), 256])]
    # Same APR in both runs, so the same apr graph; the refiner's encoder is a fine-tuned copy.
    assert paper.graphs["apr"].sha256 == load_manifest(pipeline_bundle).graphs["apr"].sha256
    image = np.random.default_rng(0).normal(size=(1, 3, paper.preprocess.crop_size, paper.preprocess.crop_size))
    feeds = {"image": image.astype(np.float32)}
    run = {name: ort.InferenceSession(str(pipeline_paper_bundle / paper.graphs[name].file),
                                      providers=["CPUExecutionProvider"]) for name in ("apr", "image_encoder")}
    apr_latent_x = run["apr"].run(["latent_x_all"], feeds)[0]
    encoder_latent_x = run["image_encoder"].run(["latent_x_all"], feeds)[0]
    assert np.abs(apr_latent_x - encoder_latent_x).max() > 1e-3


def test_quantized_bundle_loads_and_runs(pipeline_bundle, tmp_path):
    out = quantize_bundle(pipeline_bundle, tmp_path / "int8")
    fp32, int8 = load_manifest(pipeline_bundle), load_manifest(out, verify=True)
    assert int8.quantized is True
    assert int8.bundle_id != fp32.bundle_id
    assert int8.model_dump(exclude={"bundle_id", "created_utc", "graphs", "quantized"}) == \
        fp32.model_dump(exclude={"bundle_id", "created_utc", "graphs", "quantized"})
    for name, spec in int8.graphs.items():
        assert (spec.inputs, spec.outputs) == (fp32.graphs[name].inputs, fp32.graphs[name].outputs)
        graph = onnx.load(str(out / spec.file)).graph
        assert {"DynamicQuantizeLinear", "MatMulInteger"} <= {node.op_type for node in graph.node}
        assert (out / spec.file).stat().st_size < 0.6 * (pipeline_bundle / spec.file).stat().st_size
        # uint8 weights: on CPUs without VNNI (AVX2 only) onnxruntime's u8 x s8 products saturate.
        initializers = {init.name: init for init in graph.initializer}
        matmul_weights = [onnx.numpy_helper.to_array(initializers[node.input[1]])
                          for node in graph.node if node.op_type == "MatMulInteger" and node.input[1] in initializers]
        assert matmul_weights and all(w.dtype == np.uint8 for w in matmul_weights)
        assert all(w.size >= quantize.MIN_QUANTIZED_WEIGHTS for w in matmul_weights)
    # The quaternion product by its 16x4 sign table stays a float32 MatMul in the int8 refine step.
    assert quantize.small_matmuls(onnx.load(str(out / int8.graphs["refine_step"].file)))
    # refine_unrolled is chained from the int8 refine_step: its weights are stored once, not per step.
    weights = {name: {init.name for init in onnx.load(str(out / int8.graphs[name].file)).graph.initializer}
               for name in ("refine_step", "refine_unrolled")}
    assert weights["refine_step"] <= weights["refine_unrolled"]
    assert (out / "refine_unrolled.onnx").stat().st_size < 1.5 * (out / "refine_step.onnx").stat().st_size

    assert (out / int8.scene_map.file).read_bytes() == (pipeline_bundle / fp32.scene_map.file).read_bytes()
    localizers = [Localizer.from_bundle(b, threads=1) for b in (pipeline_bundle, out)]
    for sample in int8.samples:
        image = load_rgb(out / sample.file)
        want, got = (loc.localize(image, iterations=3) for loc in localizers)
        assert np.isfinite(got.pose.position_m).all()
        assert np.linalg.norm(got.pose.quaternion_wxyz) == pytest.approx(1.0, abs=1e-5)
        assert got.scene_id == want.scene_id
        pos_m, rot_deg = pose_errors(np.array([got.apr_pose.position_m]), np.array([got.apr_pose.quaternion_wxyz]),
                                     np.array([want.apr_pose.position_m]), np.array([want.apr_pose.quaternion_wxyz]))
        assert pos_m[0] < 0.1 and rot_deg[0] < 2.0  # int8 weights move the APR estimate a little, not far


def test_refuses_to_quantize_twice(pipeline_bundle, tmp_path):
    once = quantize_bundle(pipeline_bundle, tmp_path / "int8")
    with pytest.raises(BundleError, match="already quantized"):
        quantize_bundle(once, tmp_path / "int8-again")


def _integer_weights(graph_file: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{node name: (weight, weight zero point)} of the graph's MatMulInteger nodes."""
    graph = onnx.load(str(graph_file)).graph
    values = {init.name: onnx.numpy_helper.to_array(init) for init in graph.initializer}
    return {node.name: (values[node.input[1]], values[node.input[3]])
            for node in graph.node if node.op_type == "MatMulInteger" and node.input[1] in values}


def test_unsigned_weights_keeps_the_model_of_an_int8_weight_bundle(pipeline_bundle, tmp_path, monkeypatch):
    """A bundle quantized with int8 weights, as before the uint8 rule, gets uint8 weights of the same
    values, and localizes as the float32 bundle does on any x86 CPU."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    def signed_weights(src, dst, mode="int8"):
        quantize_dynamic(Path(src), Path(dst), op_types_to_quantize=["MatMul"], per_channel=True,
                         weight_type=QuantType.QInt8, extra_options={"MatMulConstBOnly": True})
        return Path(dst)

    monkeypatch.setattr(quantize, "quantize_graph", signed_weights)
    s8 = quantize_bundle(pipeline_bundle, tmp_path / "s8")
    monkeypatch.undo()
    u8 = unsigned_weights_bundle(s8, tmp_path / "u8")
    before, after = load_manifest(s8), load_manifest(u8, verify=True)
    assert after.bundle_id != before.bundle_id and after.quantized
    assert after.model_dump(exclude={"bundle_id", "created_utc", "graphs"}) == \
        before.model_dump(exclude={"bundle_id", "created_utc", "graphs"})
    for name in ("apr", "refine_step"):
        signed, unsigned = (_integer_weights(b / m.graphs[name].file) for b, m in ((s8, before), (u8, after)))
        assert signed and signed.keys() == unsigned.keys()
        for node, (weight, zero_point) in signed.items():
            assert weight.dtype == zero_point.dtype == np.int8
            assert unsigned[node][0].dtype == unsigned[node][1].dtype == np.uint8
            np.testing.assert_array_equal(unsigned[node][0].astype(np.int16), weight.astype(np.int16) + 128)
            np.testing.assert_array_equal(unsigned[node][1].astype(np.int16), zero_point.astype(np.int16) + 128)
    assert _integer_weights(u8 / after.graphs["refine_unrolled"].file)  # chained anew from the uint8 step

    float32, converted = (Localizer.from_bundle(b, threads=1) for b in (pipeline_bundle, u8))
    for sample in after.samples:
        image = load_rgb(u8 / sample.file)
        want, got = float32.localize(image, iterations=3), converted.localize(image, iterations=3)
        pos_m, rot_deg = pose_errors(np.array([got.apr_pose.position_m]), np.array([got.apr_pose.quaternion_wxyz]),
                                     np.array([want.apr_pose.position_m]), np.array([want.apr_pose.quaternion_wxyz]))
        assert pos_m[0] < 0.1 and rot_deg[0] < 2.0
    with pytest.raises(BundleError, match="is not quantized"):
        unsigned_weights_bundle(pipeline_bundle, tmp_path / "from-float32")


def test_tokens_refine_graphs_never_project_the_image_tokens(pipeline_tokens_bundle):
    """The refine graphs attend to the 'memory' input without multiplying it by a weight (export_form): no
    MatMul or Gemm takes the image tokens (or a reshape or transpose of them) and an initializer; the APR
    graph that produces them is exported as trained."""
    manifest = load_manifest(pipeline_tokens_bundle)
    for name in ("refine_step", "refine_unrolled"):
        graph = onnx.load(str(pipeline_tokens_bundle / manifest.graphs[name].file)).graph
        weights = {init.name for init in graph.initializer}
        reach, products = {"memory"}, []
        for node in graph.node:  # topological order: follow the tokens through layout-only nodes
            if node.input and node.input[0] in reach and node.op_type in ("Reshape", "Transpose", "Identity"):
                reach.update(node.output)
            if node.op_type in ("MatMul", "Gemm") and set(node.input) & reach:
                products.append(node)
        assert products, name  # the tokens are read (scores and weighted sums)
        assert not [n.name for n in products if set(n.input) & weights], name
