"""Provenance: file digests, the two dataset hashes, package versions, UTC times."""

from datetime import datetime
from pathlib import Path

import numpy as np

from larpose.provenance import (
    LABEL_FILES,
    canonical_csv,
    dataset_files_hash,
    dataset_labels_hash,
    file_sha256,
    package_versions,
    utc_now,
)


def test_file_sha256_known_digest(tmp_path: Path):
    (tmp_path / "f").write_bytes(b"abc")
    assert file_sha256(tmp_path / "f", chunk_bytes=2) == (
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    )


def _folder(root: Path) -> Path:
    (root / "labels").mkdir(parents=True)
    (root / "scenes.json").write_text('{"scenes": ["a"]}')
    (root / "labels" / "train.csv").write_text("x\n")
    (root / "a").mkdir()
    (root / "a" / "frame.png").write_bytes(b"pixels")
    (root / "plots").mkdir()
    (root / "plots" / "p.png").write_bytes(b"plot")
    return root


def test_the_files_hash_reads_every_file_but_the_excluded_and_the_labels_hash_only_the_labels(tmp_path: Path):
    root = _folder(tmp_path / "d")
    files, labels = dataset_files_hash(root, ("plots/",)), dataset_labels_hash(root)
    assert files != labels
    (root / "plots" / "p.png").write_bytes(b"another plot")
    assert dataset_files_hash(root, ("plots/",)) == files
    assert dataset_files_hash(root) != dataset_files_hash(root, ("plots/",))
    (root / "a" / "frame.png").write_bytes(b"other pixels")
    assert dataset_files_hash(root, ("plots/",)) != files
    assert dataset_labels_hash(root) == labels  # pixels are not labels
    (root / "labels" / "train.csv").write_text("y\n")
    assert dataset_labels_hash(root) != labels
    assert "labels/train.csv" in LABEL_FILES


def _labels(root: Path, t: float, q: float, path: str = "a/seq-01/frame-000000.color.png") -> Path:
    (root / "labels").mkdir(parents=True, exist_ok=True)
    (root / "scenes.json").write_text('{"scenes": ["a"]}')
    (root / "labels" / "train.csv").write_text(
        "scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4\n"
        f"a,train,seq-01,{path},{t!r},2.401298956041,1.5,{q!r},-0.6959925265362252,0.4171824804671552,0.0\n")
    return root


def test_the_labels_hash_ignores_last_bit_differences_of_a_render_on_another_cpu(tmp_path: Path):
    t, q = 0.6689482671672271, 0.47107056897955585
    reference = dataset_labels_hash(_labels(tmp_path / "ref", t, q))
    # what two CPU kinds' float64 kernels were measured to differ by: up to 2e-15 in a pose
    last_bits = _labels(tmp_path / "other", float(np.nextafter(t, 1.0) + 1e-15), float(np.nextafter(q, 0.0)))
    assert dataset_labels_hash(last_bits) == reference
    assert dataset_labels_hash(_labels(tmp_path / "moved", t + 2e-6, q)) != reference
    assert dataset_labels_hash(_labels(tmp_path / "turned", t, q - 2e-6)) != reference
    assert dataset_labels_hash(_labels(tmp_path / "renamed", t, q, "a/seq-01/frame-000001.color.png")) != reference


def test_canonical_csv_rounds_numbers_only_and_has_no_negative_zero():
    text = 'scene,img_path,t1,q4\naisle,"a,b/frame-1.png",-1e-17,0.12345649\n'
    assert canonical_csv(text) == b'scene,img_path,t1,q4\naisle,"a,b/frame-1.png",0.000000,0.123456\n'
    assert canonical_csv(text.replace("-1e-17", "1e-17")) == canonical_csv(text)


def test_package_versions_keep_the_order_and_name_what_is_missing():
    versions = package_versions(["numpy", "python", "no-such-package-xyz"])
    assert list(versions) == ["numpy", "python", "no-such-package-xyz"]
    assert versions["no-such-package-xyz"] == "not installed"
    assert versions["python"].count(".") == 2


def test_utc_now_is_iso_8601_utc_in_whole_seconds():
    stamp = datetime.fromisoformat(utc_now())
    assert stamp.utcoffset().total_seconds() == 0 and stamp.microsecond == 0
