"""The reference CSV labels: ``scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4``.

One row per image: ``img_path`` relative to the dataset folder, t = camera centre in world (m),
q = camera-to-world rotation, w first (q1 = w). Floats are written with ``repr``, the shortest
text that reads back to the same float64, so write -> read loses nothing.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from larpose.data.scene_list import SceneList
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_write_text
from larpose.pose import normalize_quat

COLUMNS = ("scene", "split", "seq", "img_path", "t1", "t2", "t3", "q1", "q2", "q3", "q4")
SPLITS = ("train", "val", "test")
QUAT_NORM_TOLERANCE = 1e-3
"""A label quaternion whose norm differs from 1 by more than this is not a rotation."""


@dataclass(frozen=True, eq=False)
class LabelTable:
    """N labelled images as parallel arrays.

    scene, split, seq, img_path: (N,) str. t: (N, 3) float64 metres, camera centre in world.
    q: (N, 4) float64 camera-to-world rotation, w first, normalised to unit with w >= 0 here.
    source / source_lines: the file the rows were read from and each row's line in it (1-based),
    used to name the line in later errors; None for tables built in memory.
    """

    scene: np.ndarray
    split: np.ndarray
    seq: np.ndarray
    img_path: np.ndarray
    t: np.ndarray
    q: np.ndarray
    source: Path | None = field(default=None, repr=False)
    source_lines: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        n = len(self.scene)
        for name in ("scene", "split", "seq", "img_path"):
            column = np.asarray(getattr(self, name), dtype=np.str_).reshape(-1)
            if len(column) != n:
                raise ValueError(f"column {name} has {len(column)} rows, scene has {n}")
            object.__setattr__(self, name, column)
        t = np.asarray(self.t, dtype=np.float64)
        q = np.asarray(self.q, dtype=np.float64)
        if n == 0:
            t, q = t.reshape(0, 3), q.reshape(0, 4)
        if t.shape != (n, 3) or q.shape != (n, 4):
            raise ValueError(f"t must be ({n}, 3) and q ({n}, 4), got {t.shape} and {q.shape}")
        if not (np.isfinite(t).all() and np.isfinite(q).all()):
            raise ValueError("t and q must be finite")
        bad = np.abs(np.linalg.norm(q, axis=-1) - 1) > QUAT_NORM_TOLERANCE
        if bad.any():
            raise ValueError(f"row {int(np.argmax(bad))}: q is not a unit quaternion")
        bad_split = ~np.isin(self.split, SPLITS)
        if bad_split.any():
            raise ValueError(f"row {int(np.argmax(bad_split))}: split must be one of {SPLITS}")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "q", _unit_quat(q) if n else q)
        if self.source is not None:
            object.__setattr__(self, "source", Path(self.source))
        if self.source_lines is not None:
            lines = np.asarray(self.source_lines, dtype=np.int64).reshape(-1)
            if len(lines) != n:
                raise ValueError(f"source_lines has {len(lines)} entries for {n} rows")
            object.__setattr__(self, "source_lines", lines)

    def __len__(self) -> int:
        return len(self.scene)

    @classmethod
    def concat(cls, tables: list[LabelTable]) -> LabelTable:
        """The rows of every table, in order (sources dropped)."""
        if not tables:
            return cls.empty()
        return cls(**{name: np.concatenate([getattr(t, name) for t in tables])
                      for name in ("scene", "split", "seq", "img_path", "t", "q")})

    @classmethod
    def empty(cls) -> LabelTable:
        """A table of no rows."""
        none = np.zeros(0, dtype=np.str_)
        return cls(scene=none, split=none, seq=none, img_path=none, t=np.zeros((0, 3)), q=np.zeros((0, 4)))

    def select(self, mask_or_indices: np.ndarray) -> LabelTable:
        """The rows picked by a boolean mask (N,) or an integer index array, in that order."""
        idx = np.asarray(mask_or_indices)
        if idx.dtype == bool:
            if idx.shape != (len(self),):
                raise ValueError(f"mask must have shape ({len(self)},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        elif idx.size == 0:
            idx = idx.astype(np.int64)
        elif not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"select takes a boolean mask or integer indices, got dtype {idx.dtype}")
        return LabelTable(
            scene=self.scene[idx],
            split=self.split[idx],
            seq=self.seq[idx],
            img_path=self.img_path[idx],
            t=self.t[idx],
            q=self.q[idx],
            source=self.source,
            source_lines=None if self.source_lines is None else self.source_lines[idx],
        )

    def scene_ids(self, scene_list: SceneList) -> np.ndarray:
        """(N,) int64 scene ids from the stable scene list; DatasetFormatError on an unknown scene."""
        lookup = {name: i for i, name in enumerate(scene_list.names)}
        ids = np.empty(len(self), dtype=np.int64)
        for row, name in enumerate(self.scene):
            if name not in lookup:
                where = f" {scene_list.source}" if scene_list.source else ""
                message = f"scene {str(name)!r} is not in the scene list{where} {list(scene_list.names)}"
                if self.source is None:
                    raise DatasetFormatError("<labels in memory>", f"row {row}: {message}")
                line = None if self.source_lines is None else int(self.source_lines[row])
                raise DatasetFormatError(self.source, message, line=line)
            ids[row] = lookup[name]
        return ids

    @classmethod
    def read(cls, path: str | Path) -> LabelTable:
        """Read a label CSV; DatasetFormatError naming the file and line on any malformed row."""
        path = Path(path)
        if not path.is_file():
            raise DatasetFormatError(path, "label file is missing")
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise DatasetFormatError(path, "not UTF-8 text") from None
        reader = csv.reader(io.StringIO(text, newline=""))
        header = next(reader, None)
        if header is None or tuple(h.strip() for h in header) != COLUMNS:
            raise DatasetFormatError(path, f"header must be {','.join(COLUMNS)}, got {header}", line=1)
        strings: list[list[str]] = []
        numbers: list[list[float]] = []
        lines: list[int] = []
        for row in reader:
            line = reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                continue
            if len(row) != len(COLUMNS):
                raise DatasetFormatError(path, f"expected {len(COLUMNS)} fields, got {len(row)}", line=line)
            text_fields = [v.strip() for v in row[:4]]
            for name, value in zip(COLUMNS[:4], text_fields):
                if not value:
                    raise DatasetFormatError(path, f"{name} is empty", line=line)
            if text_fields[1] not in SPLITS:
                raise DatasetFormatError(path, f"split must be one of {SPLITS}, got {text_fields[1]!r}", line=line)
            pose = [_parse_float(path, line, name, value) for name, value in zip(COLUMNS[4:], row[4:])]
            _check_quaternion(path, line, pose[3:])
            strings.append(text_fields)
            numbers.append(pose)
            lines.append(line)
        columns = list(zip(*strings)) if strings else [(), (), (), ()]
        pose_n7 = np.array(numbers, dtype=np.float64).reshape(-1, 7)
        return cls(
            scene=np.array(columns[0], dtype=np.str_),
            split=np.array(columns[1], dtype=np.str_),
            seq=np.array(columns[2], dtype=np.str_),
            img_path=np.array(columns[3], dtype=np.str_),
            t=pose_n7[:, :3],
            q=pose_n7[:, 3:],
            source=path,
            source_lines=np.array(lines, dtype=np.int64),
        )

    def write(self, path: str | Path) -> Path:
        """Write the CSV atomically (header + one row per image); returns the path."""
        return atomic_write_text(path, self.to_csv())

    def to_csv(self) -> str:
        """The CSV text: header, then one row per image, floats as repr."""
        out = io.StringIO()
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow(COLUMNS)
        for i in range(len(self)):
            writer.writerow(
                [self.scene[i], self.split[i], self.seq[i], self.img_path[i]]
                + [repr(float(v)) for v in self.t[i]]
                + [repr(float(v)) for v in self.q[i]]
            )
        return out.getvalue()


def _unit_quat(q: np.ndarray) -> np.ndarray:
    """normalize_quat, but rows already unit to within 1e-15 keep their bits (only w >= 0 is
    enforced), so read -> write -> read -> write reaches a fixed point after one pass."""
    unit = np.abs(np.linalg.norm(q, axis=-1, keepdims=True) - 1) <= 1e-15
    return np.where(unit, np.where(q[:, :1] < 0, -q, q), normalize_quat(q))


def _parse_float(path: Path, line: int, name: str, value: str) -> float:
    try:
        number = float(value)
    except ValueError:
        raise DatasetFormatError(path, f"{name} is not a number: {value!r}", line=line) from None
    if not math.isfinite(number):
        raise DatasetFormatError(path, f"{name} is not finite: {value!r}", line=line)
    return number


def _check_quaternion(path: Path, line: int, q: list[float]) -> None:
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1) > QUAT_NORM_TOLERANCE:
        raise DatasetFormatError(
            path, f"quaternion has norm {norm:.6g}, not 1 (within {QUAT_NORM_TOLERANCE:g}): not a rotation",
            line=line,
        )
