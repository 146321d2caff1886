"""The stable scene list: scene name -> scene id, stored with the dataset and with every model.

A scene's id is its index in ``DIR/scenes.json`` (``{"scenes": ["aisle", "checkout", ...]}``).
The list is written once (by ``larpose data synth``, or alphabetically by ``larpose data index``
when absent) and then only read: training copies it into every checkpoint and bundle, so ids
never depend on which scenes a particular CSV happens to contain. (The reference code recomputes
ids alphabetically per CSV, so a single-scene test file gets id 0 whatever the scene.)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from larpose.data.json_file import read_dataset_json
from larpose.errors import DatasetFormatError
from larpose.fsio import atomic_write_json

SCENES_FILE = "scenes.json"
_FORBIDDEN_CHARS = set(',/\\"\n\r\t')


@dataclass(frozen=True)
class SceneList:
    """Scene names in id order. ``source`` is the file it was read from, if any."""

    names: tuple[str, ...]
    source: Path | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        names = tuple(self.names)
        object.__setattr__(self, "names", names)
        problem = _names_problem(names)
        if problem:
            raise ValueError(problem)

    def __len__(self) -> int:
        return len(self.names)

    def __contains__(self, name: object) -> bool:
        return name in self.names

    def id_of(self, name: str) -> int:
        """Scene id of `name`; KeyError naming the known scenes if it is not in the list."""
        try:
            return self.names.index(name)
        except ValueError:
            where = f" ({self.source})" if self.source else ""
            raise KeyError(f"unknown scene {name!r}; the scene list{where} has {list(self.names)}") from None

    @classmethod
    def read(cls, path: str | Path) -> SceneList:
        path = Path(path)
        obj = read_dataset_json(path, "scene list")
        if not isinstance(obj, dict) or set(obj) != {"scenes"}:
            raise DatasetFormatError(path, 'expected an object {"scenes": [names...]} and no other keys')
        names = obj["scenes"]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise DatasetFormatError(path, '"scenes" must be a list of strings')
        problem = _names_problem(names)
        if problem:
            raise DatasetFormatError(path, problem)
        return cls(tuple(names), source=path)

    def write(self, path: str | Path) -> Path:
        """Write ``{"scenes": [...]}`` atomically; returns the path."""
        return atomic_write_json(path, {"scenes": list(self.names)})

    @classmethod
    def for_dataset(cls, dataset_dir: str | Path) -> SceneList:
        """The scene list of a dataset folder, ``DIR/scenes.json``."""
        return cls.read(Path(dataset_dir) / SCENES_FILE)

    def check_dataset(self, dataset_dir: str | Path, reference: str | Path) -> None:
        """DatasetFormatError (naming DIR/scenes.json) unless the dataset folder lists exactly these
        scenes in this order (its scene ids are this list's); `reference` names where they come from."""
        names = SceneList.for_dataset(dataset_dir).names
        if names != self.names:
            raise DatasetFormatError(
                Path(dataset_dir) / SCENES_FILE,
                f"scenes differ: these walks hold scenes {list(names)}, {reference} {list(self.names)}")


def _names_problem(names: tuple[str, ...] | list[str]) -> str | None:
    """Why `names` is not a valid scene list, or None."""
    if not names:
        return "the scene list is empty"
    for name in names:
        if not isinstance(name, str) or not name.strip() or name != name.strip():
            return f"scene name {name!r} is empty or has surrounding whitespace"
        if _FORBIDDEN_CHARS & set(name):
            return f"scene name {name!r} contains one of , / \\ \" or a control character"
    seen: set[str] = set()
    for name in names:
        if name in seen:
            return f"scene {name!r} is listed twice"
        seen.add(name)
    return None
