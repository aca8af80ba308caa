"""Atomic file writes and resolved-config files.

Every output is written to a temporary file in the destination folder, fsynced, then renamed over
the destination: a crash or an error leaves either the previous file or the new one, never half
of one.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "to_jsonable", "write_config"]


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(value: Any) -> Any:
    """Convert dataclasses, numpy arrays/scalars, paths and enums into JSON-serialisable values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def atomic_write_json(path: str | Path, value: Any, *, indent: int = 2) -> Path:
    """Write ``value`` (dataclasses and numpy allowed) as JSON, atomically."""
    return atomic_write_text(path, json.dumps(to_jsonable(value), indent=indent) + "\n")


def write_config(output_path: str | Path, config: Any) -> Path:
    """Save the resolved config next to an output: ``<output>.config.json`` (or inside a folder)."""
    output_path = Path(output_path)
    if output_path.is_dir():
        target = output_path / "config.json"
    else:
        target = output_path.with_name(output_path.name + ".config.json")
    return atomic_write_json(target, {"type": type(config).__name__, "config": config})
