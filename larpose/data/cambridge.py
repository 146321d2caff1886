"""Cambridge Landmarks label files, ``<Scene>/dataset_train.txt`` and ``dataset_test.txt``.

Three header lines (a title, ``ImageFile, Camera Position [X Y Z W P Q R]``, a blank line), then
one line per image: ``seq1/frame00001.png X Y Z W P Q R`` (position in metres, quaternion w first).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

import numpy as np

from larpose.data.labels_csv import QUAT_NORM_TOLERANCE, LabelTable
from larpose.errors import DatasetFormatError

HEADER_LINES = 3
_SPLIT_FROM_NAME = re.compile(r"dataset_(train|test)\.txt")


def read_cambridge(
    path: str | Path, scene: str | None = None, split: Literal["train", "test"] | None = None
) -> LabelTable:
    """Labels of one Cambridge Landmarks file as a LabelTable.

    scene defaults to the parent folder's name (``KingsCollege``), split to the file name
    (``dataset_train.txt`` -> train), seq to the image path's first component (``seq8``), and
    img_path is ``<scene>/<path in the file>``, relative to the folder above the scene.

    The quaternion is read as given, w first (W P Q R), and taken as camera-to-world like
    7Scenes; which frame Cambridge's quaternions are in was NOT verified (research notes,
    reference-code.md §4.3: the reference code also reads them as given). Check this before
    trusting orientation errors or relative poses on Cambridge.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, "Cambridge label file is missing")
    scene = scene if scene is not None else path.resolve().parent.name
    if split is None:
        match = _SPLIT_FROM_NAME.fullmatch(path.name)
        if not match:
            raise DatasetFormatError(path, "cannot tell the split from the file name; pass split='train' or 'test'")
        split = match.group(1)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError:
        raise DatasetFormatError(path, "not UTF-8 text") from None
    if len(lines) < 2 or not lines[1].strip().lower().startswith("imagefile"):
        raise DatasetFormatError(path, "expected 3 header lines, the second starting with 'ImageFile'", line=2)

    img_paths, seqs, numbers, line_numbers = [], [], [], []
    for number, text in enumerate(lines[HEADER_LINES:], start=HEADER_LINES + 1):
        fields = text.split()
        if not fields:
            continue
        if len(fields) != 8:
            raise DatasetFormatError(path, f"expected 'path X Y Z W P Q R' (8 fields), got {len(fields)}", line=number)
        image, values = fields[0], fields[1:]
        try:
            pose = [float(v) for v in values]
        except ValueError:
            raise DatasetFormatError(path, f"not a number among {values}", line=number) from None
        if not np.isfinite(pose).all():
            raise DatasetFormatError(path, f"non-finite value among {values}", line=number)
        norm = float(np.linalg.norm(pose[3:]))
        if abs(norm - 1) > QUAT_NORM_TOLERANCE:
            raise DatasetFormatError(path, f"quaternion has norm {norm:.6g}, not 1: not a rotation", line=number)
        parts = Path(image).parts
        if len(parts) < 2 or Path(image).is_absolute():
            raise DatasetFormatError(path, f"image path {image!r} is not 'seqN/frame.png'", line=number)
        img_paths.append(f"{scene}/{image}")
        seqs.append(parts[0])
        numbers.append(pose)
        line_numbers.append(number)

    pose_n7 = np.array(numbers, dtype=np.float64).reshape(-1, 7)
    n = len(img_paths)
    return LabelTable(
        scene=np.array([scene] * n, dtype=np.str_),
        split=np.array([split] * n, dtype=np.str_),
        seq=np.array(seqs, dtype=np.str_),
        img_path=np.array(img_paths, dtype=np.str_),
        t=pose_n7[:, :3],
        q=pose_n7[:, 3:],
        source=path,
        source_lines=np.array(line_numbers, dtype=np.int64),
    )
