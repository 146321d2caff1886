"""Where a file came from: file digests, the two dataset hashes, package versions, UTC times (torch-free).

Two dataset hashes, for two jobs:

- ``dataset_files_hash``: every file of a rendered folder (``synth.json``'s ``dataset_hash``), to
  check that a re-render is byte-identical; reading it means reading the whole dataset.
- ``dataset_labels_hash``: the scene list, intrinsics and label CSVs only, their numbers to six
  decimals (a checkpoint's and a bundle manifest's ``dataset.hash``), to check that a run is
  evaluated or exported on the frames and labels it was trained on, also where the dataset was
  rendered on another machine; cheap enough to check on every load.
"""

from __future__ import annotations

import csv
import hashlib
import io
import platform
from collections.abc import Iterable
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

LABEL_FILES = ("scenes.json", "intrinsics.json", "labels/train.csv", "labels/val.csv", "labels/test.csv")
"""The files ``dataset_labels_hash`` covers (those present)."""


def file_sha256(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Lowercase hex sha256 of a file's bytes, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


def combine_digests(digests: dict[str, str]) -> str:
    """sha256 over lines ``<relative path>  <file sha256>\\n`` sorted by path (POSIX separators)."""
    h = hashlib.sha256()
    for path in sorted(digests):
        h.update(f"{path}  {digests[path]}\n".encode())
    return h.hexdigest()


def dataset_files_hash(root: str | Path, exclude: Iterable[str] = ()) -> str:
    """``combine_digests`` of every file below `root` but those whose relative POSIX path equals or
    starts with an entry of `exclude` (``larpose.synth.render.HASH_EXCLUDES`` for synth.json's)."""
    root, exclude = Path(root), tuple(exclude)
    digests = {}
    for path in root.rglob("*"):
        relative = path.relative_to(root).as_posix()
        if path.is_file() and not relative.startswith(exclude):
            digests[relative] = file_sha256(path)
    return combine_digests(digests)


def dataset_labels_hash(data_dir: str | Path) -> str:
    """sha256 over the dataset's scene list, intrinsics and label CSVs (``LABEL_FILES``, those present),
    each CSV read as ``canonical_csv``.

    The labels hold every image path and pose, so two folders with the same hash hold the same
    frames and labels to ``LABEL_DECIMALS`` decimals; image pixels are not hashed (that would read
    the whole dataset).
    """
    data_dir = Path(data_dir)
    digest = hashlib.sha256()
    for name in LABEL_FILES:
        path = data_dir / name
        if path.is_file():
            content = canonical_csv(path.read_text()) if path.suffix == ".csv" else path.read_bytes()
            digest.update(name.encode() + b"\0" + content + b"\0")
    return digest.hexdigest()


LABEL_DECIMALS = 6
"""Decimals of the numbers ``dataset_labels_hash`` compares: 1 um in position, 1e-6 in a quaternion
component. Renders of one benchmark on different CPU kinds differ by up to 2e-15 in a pose (numpy's
float64 kernels depend on the CPU's vector extensions); the chance that such a difference crosses a
rounding boundary at six decimals anywhere in a 27,000-frame dataset is under 1e-4."""


def canonical_csv(text: str) -> bytes:
    """`text`'s rows with every field that parses as a number written with ``LABEL_DECIMALS``
    decimals (no negative zero), the other fields as they are, one row per line."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    for row in csv.reader(io.StringIO(text)):
        writer.writerow([_canonical_number(field) for field in row])
    return out.getvalue().encode()


def _canonical_number(field: str) -> str:
    try:
        value = float(field)
    except ValueError:
        return field
    text = f"{value:.{LABEL_DECIMALS}f}"
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def cpu_model() -> str:
    """The CPU's marketing name (Linux /proc/cpuinfo "model name"), else platform.processor()."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def package_versions(packages: Iterable[str]) -> dict[str, str]:
    """{name: installed version} in the order given ("not installed" when absent); the name
    "python" gives the interpreter's version."""
    versions = {}
    for name in packages:
        if name == "python":
            versions[name] = platform.python_version()
            continue
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def utc_now() -> str:
    """The current time as ISO 8601 UTC, whole seconds (``2026-01-01T00:00:00+00:00``)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")
