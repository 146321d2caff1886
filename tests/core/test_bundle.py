"""Bundle manifest: validation, file and checksum checks, atomic writing (no ONNX needed)."""

import json
from pathlib import Path

import pytest

from larpose.bundle import (
    GRAPH_IO,
    MANIFEST_NAME,
    POSE_CONVENTION,
    BundleManifest,
    Preprocess,
    Sample,
    TENSORS,
    TensorSpec,
    bundle_id_for,
    graph_spec,
    load_manifest,
    write_bundle,
)
from larpose.errors import BundleError, ChecksumMismatch
from larpose.provenance import file_sha256


def _build(tmp: Path, payload: bytes = b"apr-graph") -> BundleManifest:
    (tmp / "apr.onnx").write_bytes(payload)
    (tmp / "refine_step.onnx").write_bytes(b"refine-graph")
    (tmp / "weights.bin").write_bytes(b"\x00" * 10)
    (tmp / "samples").mkdir()
    (tmp / "samples" / "a-000.png").write_bytes(b"png")
    sizes = {"S": 2, "H": 8, "W": 8, "D": 4, "M": 5}

    def specs(names):  # the contract's dtype and shape, its symbols resolved
        return [TensorSpec(name=n, dtype=TENSORS[n][0], shape=[sizes.get(d, d) for d in TENSORS[n][1]])
                for n in names]

    graphs = {
        "apr": graph_spec(tmp, "apr.onnx", *map(specs, GRAPH_IO["apr"]), data_files=["weights.bin"]),
        "refine_step": graph_spec(tmp, "refine_step.onnx", *map(specs, GRAPH_IO["refine_step"])),
    }
    return BundleManifest(
        bundle_id=bundle_id_for(graphs),
        created_utc="2026-01-01T00:00:00Z",
        scenes=["a", "b"],
        visual_encoder="shared",
        preprocess=Preprocess(resize_shorter=10, crop_size=8, mean=(0.5, 0.5, 0.5), std=(0.25, 0.25, 0.25)),
        graphs=graphs,
        opset=18,
        default_iterations=2,
        max_iterations=8,
        pose_convention=POSE_CONVENTION,
        training={"apr": {"layers": 1}},
        dataset={"name": "tiny", "hash": "abc"},
        versions={"larpose": "0.1.0"},
        samples=[Sample(file="samples/a-000.png", scene="a", t=(1.0, 2.0, 3.0), q=(1.0, 0.0, 0.0, 0.0))],
    )


@pytest.fixture
def bundle(tmp_path: Path) -> Path:
    return write_bundle(tmp_path / "bundle", _build)


def test_round_trip(bundle: Path):
    manifest = load_manifest(bundle)
    assert manifest.scenes == ["a", "b"]
    assert manifest.scene_id("b") == 1
    assert manifest.graphs["apr"].sha256 == file_sha256(bundle / "apr.onnx")
    assert manifest.graphs["apr"].data_files[0].file == "weights.bin"
    assert manifest.graphs["refine_step"].output_names() == ["refined_pose", "rel_pose"]
    assert manifest.preprocess.mean == (0.5, 0.5, 0.5)
    assert manifest.files() == ["apr.onnx", "weights.bin", "refine_step.onnx", "samples/a-000.png"]
    assert sorted(p.name for p in bundle.parent.iterdir()) == ["bundle"]  # no temporary left


def test_bundle_id_depends_on_graph_digests(tmp_path: Path):
    (tmp_path / "x").mkdir()
    (tmp_path / "y").mkdir()
    one = _build(tmp_path / "x")
    two = _build(tmp_path / "y", payload=b"other")
    assert one.bundle_id.startswith("larpose-") and len(one.bundle_id) == len("larpose-") + 12
    assert one.bundle_id != two.bundle_id
    assert bundle_id_for(one.graphs) == one.bundle_id


def test_rejects_missing_folder(tmp_path: Path):
    with pytest.raises(BundleError, match="does not exist") as info:
        load_manifest(tmp_path / "nope")
    assert info.value.path == tmp_path / "nope"


def test_rejects_missing_manifest(tmp_path: Path):
    with pytest.raises(BundleError, match="missing") as info:
        load_manifest(tmp_path)
    assert info.value.path == tmp_path / MANIFEST_NAME


def test_rejects_invalid_json(bundle: Path):
    (bundle / MANIFEST_NAME).write_text('{"schema_version": 1,\n  oops}')
    with pytest.raises(BundleError, match="invalid JSON at line 2") as info:
        load_manifest(bundle)
    assert info.value.path == bundle / MANIFEST_NAME


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.update(unexpected=1), "unexpected: Extra inputs are not permitted"),
        (lambda m: m.update(schema_version=2), "schema_version 2 is not supported"),
        (lambda m: m.update(visual_encoder="paper"), "needs graphs"),
        (lambda m: m.update(default_iterations=9), "default_iterations 9 > max_iterations 8"),
        (lambda m: m.update(scenes=["a", "a"]), "scene names repeat"),
        (lambda m: m["samples"][0].update(scene="zzz"), "unknown scene 'zzz'"),
        (lambda m: m["graphs"]["apr"].update(file="../apr.onnx"), "not a plain relative path"),
        (lambda m: m["graphs"]["apr"].update(sha256="XYZ"), "not a lowercase hex sha256"),
        (lambda m: m["preprocess"].update(crop_size=11), "crop_size 11 exceeds resize_shorter 10"),
        (lambda m: m["graphs"]["refine_step"]["outputs"][0].update(name="pose"), "the contract names inputs"),
        (lambda m: m["graphs"]["apr"]["outputs"][0].update(shape=["batch", 3]), "'scene_logp' is float32 ['batch', 3]"),
        (lambda m: m["graphs"]["apr"]["inputs"][0].update(shape=["batch", 3, 8, 9]), "says float32 [batch, 3, H, W]"),
        (lambda m: m["graphs"]["refine_step"]["inputs"][3].update(dtype="float32"), "'scene' is float32"),
        (lambda m: m["graphs"]["refine_step"]["inputs"][0].update(shape=["batch", 5]), "with S=2, H=8, W=8, D=4"),
        (lambda m: m["graphs"]["refine_step"]["inputs"][2].update(shape=[1, 7]), "'pose' is float32 [1, 7]"),
    ],
)
def test_rejects_invalid_manifest(bundle: Path, edit, message):
    raw = json.loads((bundle / MANIFEST_NAME).read_text())
    edit(raw)
    (bundle / MANIFEST_NAME).write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="invalid manifest") as info:
        load_manifest(bundle, verify=False)
    assert message in str(info.value)
    assert info.value.path == bundle / MANIFEST_NAME


@pytest.mark.parametrize("file", ["refine_step.onnx", "weights.bin", "samples/a-000.png"])
def test_rejects_missing_listed_file(bundle: Path, file: str):
    (bundle / file).unlink()
    with pytest.raises(BundleError, match="listed in manifest.json but missing") as info:
        load_manifest(bundle, verify=False)
    assert info.value.path == bundle / file


@pytest.mark.parametrize("file", ["apr.onnx", "weights.bin"])
def test_rejects_checksum_mismatch(bundle: Path, file: str):
    with open(bundle / file, "ab") as f:
        f.write(b"!")
    load_manifest(bundle, verify=False)  # structure is still fine
    with pytest.raises(ChecksumMismatch) as info:
        load_manifest(bundle)
    assert info.value.path == bundle / file
    assert file_sha256(bundle / file) in str(info.value)


def test_write_bundle_failure_keeps_existing(bundle: Path):
    before = (bundle / MANIFEST_NAME).read_bytes()

    def broken(tmp: Path) -> BundleManifest:
        manifest = _build(tmp)
        (tmp / "apr.onnx").write_bytes(b"changed after hashing")
        return manifest

    with pytest.raises(ChecksumMismatch):
        write_bundle(bundle, broken, overwrite=True)
    assert (bundle / MANIFEST_NAME).read_bytes() == before
    assert sorted(p.name for p in bundle.parent.iterdir()) == ["bundle"]
    with pytest.raises(FileExistsError):
        write_bundle(bundle, _build)


def test_written_bundle_is_world_readable(bundle: Path):
    assert (bundle / MANIFEST_NAME).stat().st_mode & 0o777 == 0o644
    assert bundle.stat().st_mode & 0o777 == 0o755


def test_tokens_bundles_pass_the_image_tokens_from_the_apr_to_the_refine_step(tmp_path: Path):
    from larpose.bundle import MEMORY, graph_io

    io = graph_io("tokens")
    assert io["apr"] == (GRAPH_IO["apr"][0], GRAPH_IO["apr"][1] + (MEMORY,))
    assert io["refine_step"] == (GRAPH_IO["refine_step"][0] + (MEMORY,), GRAPH_IO["refine_step"][1])
    assert graph_io("shared") is GRAPH_IO
    plain = _build(tmp_path)
    with pytest.raises(ValueError, match="the contract names inputs"):  # a shared bundle's graphs lack memory
        BundleManifest(**dict(plain.model_dump(), visual_encoder="tokens"))


def _with_unrolled(tmp: Path, manifest: BundleManifest, steps, extra_shape=None) -> dict:
    """`manifest` as a dict with a refine_unrolled graph whose outputs have shape [batch, steps, 7]."""
    from larpose.bundle import REFINE_UNROLLED

    (tmp / "refine_unrolled.onnx").write_bytes(b"unrolled-graph")
    shape = extra_shape if extra_shape is not None else ["batch", steps, 7]
    spec = graph_spec(tmp, "refine_unrolled.onnx", manifest.graphs["refine_step"].inputs,
                      [TensorSpec(name=n, dtype="float32", shape=shape) for n in GRAPH_IO[REFINE_UNROLLED][1]])
    raw = manifest.model_dump()
    raw["graphs"][REFINE_UNROLLED] = spec.model_dump()
    return raw


def test_refine_unrolled_is_optional_and_carries_its_step_count(tmp_path: Path):
    from larpose.bundle import REFINE_UNROLLED, graph_io

    plain = _build(tmp_path)
    assert plain.unrolled_iterations is None
    unrolled = BundleManifest(**_with_unrolled(tmp_path, plain, 3))
    assert unrolled.unrolled_iterations == 3
    assert unrolled.files()[-2:] == ["refine_unrolled.onnx", "samples/a-000.png"]
    # It takes refine_step's inputs in every mode, the image tokens included in "tokens" mode.
    for mode in ("shared", "paper", "tokens"):
        assert graph_io(mode)[REFINE_UNROLLED][0] == graph_io(mode)["refine_step"][0]
    assert graph_io("tokens")[REFINE_UNROLLED][1] == ("refined_poses", "rel_poses")


@pytest.mark.parametrize("steps", [1, 9, "n"])
def test_rejects_refine_unrolled_without_a_static_step_count_in_range(tmp_path: Path, steps):
    raw = _with_unrolled(tmp_path, _build(tmp_path), steps)
    with pytest.raises(ValueError, match=r"refine_unrolled outputs have shapes .* static 2 <= N <= max_iterations \(8\)"):
        BundleManifest(**raw)


@pytest.mark.parametrize("shape", [["batch", 3, 6], ["batch", 7]])
def test_rejects_refine_unrolled_outputs_of_another_shape(tmp_path: Path, shape):
    raw = _with_unrolled(tmp_path, _build(tmp_path), 3, shape)
    with pytest.raises(ValueError, match=r"tensor 'refined_poses' is float32 .* the contract says float32 \[batch, N, 7\]"):
        BundleManifest(**raw)


def test_rejects_unknown_graphs(tmp_path: Path):
    raw = _build(tmp_path).model_dump()
    raw["graphs"]["refine_twice"] = raw["graphs"]["refine_step"]
    with pytest.raises(ValueError, match="optional: refine_unrolled"):
        BundleManifest(**raw)
