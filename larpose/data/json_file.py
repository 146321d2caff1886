"""Reading the small JSON files of a dataset (scenes.json, intrinsics.json) with errors that point."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from larpose.errors import DatasetFormatError
from larpose.fsio import read_json


def read_dataset_json(path: str | Path, what: str) -> Any:
    """The parsed content of `path`; DatasetFormatError naming the file (and line) if it is
    missing, not UTF-8 or not JSON. `what` names the file's role in the message."""
    path = Path(path)
    if not path.is_file():
        raise DatasetFormatError(path, f"{what} file is missing")
    try:
        return read_json(path)
    except json.JSONDecodeError as exc:
        raise DatasetFormatError(path, f"invalid JSON: {exc.msg}", line=exc.lineno) from None
    except UnicodeDecodeError:
        raise DatasetFormatError(path, "not UTF-8 text") from None
