"""The larpose error tree. Every error names the file (and line) it is about.

    LarposeError
    ├── DatasetFormatError    a dataset file is missing or malformed (path, line)
    ├── BundleError           a model bundle is missing, invalid or corrupt (path)
    │   └── ChecksumMismatch  a bundle file's sha256 differs from its manifest
    ├── CheckpointError       a training checkpoint cannot be read or does not match (path)
    ├── MissingExtraError     an optional dependency group is not installed
    ├── DistributedError      a data-parallel training process failed or diverged (its rank)
    └── UsageError            command-line flags that cannot go together (the flags)
"""

from __future__ import annotations

from pathlib import Path


class LarposeError(Exception):
    """Base of every error larpose raises on purpose."""


class DatasetFormatError(LarposeError):
    def __init__(self, path: str | Path, message: str, line: int | None = None):
        self.path = Path(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else str(self.path)
        super().__init__(f"{where}: {message}")


class BundleError(LarposeError):
    def __init__(self, path: str | Path, message: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class ChecksumMismatch(BundleError):
    def __init__(self, path: str | Path, expected: str, actual: str):
        super().__init__(path, f"sha256 {actual} does not match the manifest's {expected}")


class CheckpointError(LarposeError):
    def __init__(self, path: str | Path, message: str):
        self.path = Path(path)
        super().__init__(f"{self.path}: {message}")


class MissingExtraError(LarposeError):
    def __init__(self, extra: str, module: str):
        super().__init__(
            f"this command needs the '{extra}' extra ({module} is not installed): "
            f"pip install 'larpose[{extra}]'"
        )


class UsageError(LarposeError):
    """Flags that parse one by one but not together, e.g. ``--workers`` with ``--engine ray``."""


class DistributedError(LarposeError):
    """A rank of a data-parallel run failed, or the ranks' weights stopped agreeing."""
