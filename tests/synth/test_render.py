import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from larpose.cli import main as cli_main
from larpose.data import index
from larpose.data.intrinsics import Intrinsics
from larpose.data.scene_list import SceneList
from larpose.data.sevenscenes import read_depth_png, read_pose_txt, read_split_file
from larpose.errors import DatasetFormatError, LarposeError
from larpose.pose import matrix_to_pose
from larpose.provenance import dataset_files_hash
from larpose.synth.plan import SynthConfig
from larpose.synth.render import HASH_EXCLUDES, main
from larpose.synth.scenes import get_scene

from .conftest import CLEAN, TINY


def frame_files(root, scene, seq, i):
    stem = root / scene / f"seq-{seq:02d}" / f"frame-{i:06d}"
    return stem.with_name(stem.name + ".color.png"), stem.with_name(stem.name + ".depth.png"), stem.with_name(stem.name + ".pose.txt")


def test_layout_matches_the_7scenes_contract(tiny_render):
    root = tiny_render
    assert SceneList.for_dataset(root).names == ("stairs", "aisle")
    assert json.loads((root / "intrinsics.json").read_text()) == {
        "width": 64, "height": 48, "fx": 58.5, "fy": 58.5, "cx": 32.0, "cy": 24.0, "depth_unit_m": 0.001,
    }
    for scene in ("stairs", "aisle"):
        assert (root / scene / "TrainSplit.txt").read_text() == "sequence1\n"
        assert (root / scene / "TestSplit.txt").read_text() == "sequence2\n"
        assert sorted(p.name for p in (root / scene).iterdir()) == ["TestSplit.txt", "TrainSplit.txt", "ValSplit.txt", "seq-01",
                                                            "seq-02"]
        assert (root / scene / "ValSplit.txt").read_text() == ""
        for seq in (1, 2):
            assert len(list((root / scene / f"seq-{seq:02d}").iterdir())) == 3 * 3
            color, depth, pose = frame_files(root, scene, seq, 2)
            with Image.open(color) as image:
                assert (image.mode, image.size) == ("RGB", (64, 48))
            with Image.open(depth) as image:
                assert image.mode == "I;16" and image.size == (64, 48)
                raw = np.asarray(image)
            assert 300 < raw.min() and raw.max() < 10000  # millimetres: 0.3 m .. 10 m
            lines = pose.read_text().splitlines()
            assert len(lines) == 4 and all(len(line.split()) == 4 for line in lines)
            assert lines[3].split() == ["0.0", "0.0", "0.0", "1.0"]
    assert (root / "contact_sheets" / "aisle.png").stat().st_size < 300_000


def test_labels_agree_with_pose_files_and_with_data_index(tiny_render):
    root = tiny_render
    train, test = index.load_split(root, "train"), index.load_split(root, "test")
    assert len(train) == len(test) == 2 * 3
    assert train.img_path[0] == "stairs/seq-01/frame-000000.color.png"
    assert set(test.seq) == {"seq-02"} and set(train.split) == {"train"}
    for table in (train, test):
        for i in range(len(table)):
            t, q = matrix_to_pose(read_pose_txt(root / table.img_path[i].replace(".color.png", ".pose.txt")))
            np.testing.assert_array_equal(table.t[i], t)
            np.testing.assert_allclose(table.q[i], q, atol=1e-15)
            assert table.q[i, 0] >= 0
    # `larpose data index` derives the same labels from the pose files: it finds them up to date.
    before = (root / "labels" / "train.csv").read_bytes()
    assert index.main(root) == root / "labels"
    assert (root / "labels" / "train.csv").read_bytes() == before


def test_synth_json_records_config_versions_and_the_dataset_hash(tiny_render):
    meta = json.loads((tiny_render / "synth.json").read_text())
    assert meta["config"]["scenes"] == ["stairs", "aisle"]
    assert meta["config"]["frames_per_sequence"] == 3 and meta["seed"] == 0
    assert meta["sequences"]["aisle"] == {"train": [1], "val": [], "test": [2]}
    assert meta["frames"] == 12 and set(meta["versions"]) >= {"numpy", "pillow", "scikit-image"}
    assert meta["dataset_hash"] == dataset_files_hash(tiny_render, HASH_EXCLUDES)
    assert meta["dataset_hash_files"] == 12 * 3 + 6 + 3 + 2  # frames, split files, labels, json files


def test_same_seed_gives_the_same_bytes_also_with_two_worker_processes(tiny_render, tmp_path):
    """The CLI's defaults (2 spawned workers) render byte-identical files to TINY's in-process run."""
    out = tmp_path / "again"
    assert cli_main(["data", "synth", "--out", str(out), "--scenes", "stairs", "aisle", "--sequences", "1", "0", "1",
                     "--strides", "1", "1", "1", "--frames", "3", "--resolution", "64x48", "--seed", "0"]) == 0
    assert json.loads((out / "synth.json").read_text())["config"]["workers"] == 2
    assert dataset_files_hash(out, HASH_EXCLUDES) == dataset_files_hash(tiny_render, HASH_EXCLUDES)
    color = frame_files(out, "aisle", 2, 1)[0]
    assert color.read_bytes() == frame_files(tiny_render, "aisle", 2, 1)[0].read_bytes()


def test_held_out_test_split_with_another_seed(tiny_render, tmp_path):
    same = main(dataclasses.replace(TINY, splits="test", contact_sheets=False), out_dir=tmp_path / "same")
    held_out = main(dataclasses.replace(TINY, splits="test", seed=7, contact_sheets=False), out_dir=tmp_path / "seed7")
    for root in (same, held_out):
        assert read_split_file(root / "aisle" / "TrainSplit.txt") == []
        assert read_split_file(root / "aisle" / "TestSplit.txt") == [2]
        assert len(index.load_split(root, "train")) == 0 and len(index.load_split(root, "test")) == 6
        assert not (root / "aisle" / "seq-01").exists()
        assert (root / "scenes.json").read_bytes() == (tiny_render / "scenes.json").read_bytes()
        assert (root / "intrinsics.json").read_bytes() == (tiny_render / "intrinsics.json").read_bytes()
    # A sequence depends on (seed, scene, split, number) only: seed 0 renders the same test frames ...
    for i in range(3):
        assert frame_files(same, "stairs", 2, i)[0].read_bytes() == frame_files(tiny_render, "stairs", 2, i)[0].read_bytes()
    # ... another seed another trajectory through the same scene.
    t0 = index.load_split(tiny_render, "test").t
    t7 = index.load_split(held_out, "test").t
    assert np.linalg.norm(t0 - t7, axis=1).min() > 0.05


def test_validation_walks_and_frame_strides(tmp_path):
    """Splits are numbered train, val, test; a stride renders every n-th frame of a walk, named by its index."""
    config = dataclasses.replace(TINY, scenes=("aisle",), train_sequences=2, val_sequences=1, frames_per_sequence=9,
                                 train_stride=4, val_stride=2, contact_sheets=False)
    root = main(config, out_dir=tmp_path / "strided")
    assert [read_split_file(root / "aisle" / f) for f in ("TrainSplit.txt", "ValSplit.txt", "TestSplit.txt")] == \
        [[1, 2], [3], [4]]
    names = sorted(p.name for p in (root / "aisle" / "seq-01").glob("*.color.png"))
    assert names == [f"frame-{i:06d}.color.png" for i in (0, 4, 8)]
    assert len(index.load_split(root, "val")) == 5 and len(index.load_split(root, "test")) == 9
    # the strided walk is the dense walk subsampled: the same poses at the kept indices
    dense = main(dataclasses.replace(config, train_stride=1, splits="train"), out_dir=tmp_path / "dense")
    for i in (0, 4, 8):
        np.testing.assert_array_equal(read_pose_txt(frame_files(root, "aisle", 1, i)[2]),
                                      read_pose_txt(frame_files(dense, "aisle", 1, i)[2]))
        assert frame_files(root, "aisle", 1, i)[0].read_bytes() == frame_files(dense, "aisle", 1, i)[0].read_bytes()
    meta = json.loads((root / "synth.json").read_text())
    assert meta["sequences"]["aisle"] == {"train": [1, 2], "val": [3], "test": [4]}
    assert set(meta["coverage"]) == {"val", "test"}
    assert 0 <= meta["coverage"]["test"]["overall"]["covered_50cm_30deg"] <= 1
    assert meta["coverage"]["test"]["scenes"]["aisle"]["frames"] == 9


def test_default_benchmark_covers_its_test_walks_like_7scenes():
    """The default config's trajectories (no pixels rendered): >= 85 % of test frames within 0.5 m /
    30 deg of a training frame (>= 70 % in every scene) and a nearest view <= 0.30 m (mean of medians)."""
    from larpose.data.coverage import coverage
    from larpose.synth.plan import plan_labels, plan_sequences

    plans = plan_sequences(SynthConfig())
    overall = coverage(plan_labels(plans, "test"), plan_labels(plans, "train"))["overall"]
    assert len(plan_labels(plans, "train")) < 7500
    assert overall["covered_50cm_30deg"] >= 0.85 and overall["min_scene_covered_50cm_30deg"] >= 0.70
    assert overall["oracle_position_m"] <= 0.30


def backproject(root, intrinsics, a, b, world_from_b=None):
    """Colour differences (M,) of frame a's pixels re-projected into frame b, where b sees them too."""
    color_a = np.asarray(Image.open(a[0]), dtype=np.float64)
    color_b = np.asarray(Image.open(b[0]), dtype=np.float64)
    depth_a, depth_b = read_depth_png(a[1]), read_depth_png(b[1])
    world_from_a = read_pose_txt(a[2])
    world_from_b = read_pose_txt(b[2]) if world_from_b is None else world_from_b
    v, u = np.nonzero(depth_a > 0)
    z = depth_a[v, u]
    cam_a = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
    world = cam_a @ world_from_a[:3, :3].T + world_from_a[:3, 3]
    cam_b = (world - world_from_b[:3, 3]) @ world_from_b[:3, :3]
    ub = np.rint(intrinsics.fx * cam_b[:, 0] / cam_b[:, 2] + intrinsics.cx).astype(int)
    vb = np.rint(intrinsics.fy * cam_b[:, 1] / cam_b[:, 2] + intrinsics.cy).astype(int)
    inside = (cam_b[:, 2] > 0.1) & (ub >= 0) & (ub < intrinsics.width) & (vb >= 0) & (vb < intrinsics.height)
    ub, vb, zb = ub[inside], vb[inside], cam_b[inside, 2]
    visible = np.abs(depth_b[vb, ub] - zb) < 0.01 + 0.01 * zb
    src_v, src_u = v[inside][visible], u[inside][visible]
    diff = np.abs(color_a[src_v, src_u] - color_b[vb[visible], ub[visible]]).mean(axis=1)
    return diff, visible.sum() / len(z)


def test_depth_and_pose_reproject_colours_into_a_neighbouring_frame(clean_dataset):
    intrinsics = Intrinsics.for_dataset(clean_dataset)
    a, b = frame_files(clean_dataset, "aisle", 1, 0), frame_files(clean_dataset, "aisle", 1, 4)
    diff, overlap = backproject(clean_dataset, intrinsics, a, b)
    assert overlap > 0.5
    # Most pixels see the very same texel; nearest-pixel rounding on fine textures makes the rest.
    assert np.median(diff) < 2.0 and np.mean(diff < 12) > 0.65
    # The same check with frame b's pose off by 20 cm sideways fails: the test can tell.
    wrong = read_pose_txt(b[2])
    wrong[:3, 3] += 0.2 * wrong[:3, 0]
    wrong_diff, _ = backproject(clean_dataset, intrinsics, a, b, world_from_b=wrong)
    assert np.median(wrong_diff) > 5.0


def test_back_projected_depth_lies_on_the_scene_surfaces(clean_dataset):
    scene = get_scene("aisle")
    intrinsics = Intrinsics.for_dataset(clean_dataset)
    lo = np.array([b.lo for b in scene.boxes])
    hi = np.array([b.hi for b in scene.boxes])
    size = np.array(scene.size)
    for i in (0, 7):
        _, depth_path, pose_path = frame_files(clean_dataset, "aisle", 1, i)
        depth, world_from_cam = read_depth_png(depth_path), read_pose_txt(pose_path)
        v, u = np.nonzero(depth > 0)
        assert len(v) == depth.size  # a closed room: every pixel has a depth
        z = depth[v, u].astype(np.float64)
        cam = np.stack([(u - intrinsics.cx) / intrinsics.fx * z, (v - intrinsics.cy) / intrinsics.fy * z, z], axis=1)
        p = cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
        to_room = np.abs(np.concatenate([p, size - p], axis=1)).min(axis=1)
        outside = np.maximum(np.maximum(lo - p[:, None], p[:, None] - hi), 0)
        inside_gap = np.minimum(p[:, None] - lo, hi - p[:, None]).min(axis=2)  # > 0 inside a box
        to_box = np.where(inside_gap > 0, inside_gap, np.linalg.norm(outside, axis=2)).min(axis=1)
        # Millimetre depth quantisation moves a point by at most ~0.5 mm times the ray's length factor.
        assert np.minimum(to_room, to_box).max() < 0.002


def test_rejects_an_existing_folder_and_unknown_scenes(tiny_render, tmp_path):
    with pytest.raises(DatasetFormatError, match="already exists"):
        main(TINY, out_dir=tiny_render)
    with pytest.raises(LarposeError, match="unknown scenes \\['garage'\\]"):
        main(SynthConfig(scenes=("garage",)), out_dir=tmp_path / "x")
    with pytest.raises(LarposeError, match="no sequences"):
        main(SynthConfig(test_sequences=0, splits="test"), out_dir=tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_overwrite_replaces_the_folder(tmp_path):
    config = dataclasses.replace(CLEAN, frames_per_sequence=1, width=16, height=12)
    out = main(config, out_dir=tmp_path / "d")
    (out / "stale.txt").write_text("x")
    main(config, out_dir=out, overwrite=True)
    assert not (out / "stale.txt").exists() and (out / "aisle" / "seq-01" / "frame-000000.color.png").is_file()
