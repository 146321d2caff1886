"""Provenance: file digests, the two dataset hashes, package versions, UTC times."""

from datetime import datetime
from pathlib import Path

from larpose.provenance import (
    LABEL_FILES,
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


def test_package_versions_keep_the_order_and_name_what_is_missing():
    versions = package_versions(["numpy", "python", "no-such-package-xyz"])
    assert list(versions) == ["numpy", "python", "no-such-package-xyz"]
    assert versions["no-such-package-xyz"] == "not installed"
    assert versions["python"].count(".") == 2


def test_utc_now_is_iso_8601_utc_in_whole_seconds():
    stamp = datetime.fromisoformat(utc_now())
    assert stamp.utcoffset().total_seconds() == 0 and stamp.microsecond == 0
