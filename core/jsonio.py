"""JSON files: one atomic writer and one reader for every manifest, config and summary.

Atomic: the text goes to a temporary file next to the target and replaces it in one rename, so a
crash never leaves a half-written JSON file behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ma2cl.core.errors import UserError


def json_default(value: Any) -> Any:
    """JSON form of the non-JSON values jobs write: NumPy scalars and arrays, tensors, paths."""
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):  # NumPy scalars and arrays, torch tensors
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(path: Path | str, data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically (parent folders are created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=json_default) + "\n")
    os.replace(tmp, path)


def read_json(path: Path | str) -> Any:
    """Parse a JSON file; a UserError names the file when it is missing or not valid JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: not valid JSON ({e})") from None
