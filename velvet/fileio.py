"""Atomic file writes, resolved-config files, and output checks made before the work.

Every output is written to a temporary file in the destination folder, fsynced, then renamed over
the destination: a crash or an error leaves either the previous file or the new one, never half
of one. Files get the permissions the user's umask allows (like any other program's files), not
the 0600 of a bare ``mkstemp``.

Commands that change the model database validate every output path first
(:func:`check_output_path`: folder exists and is writable, name fits, not a folder, not the
database) and stage their files with :class:`StagedOutputs` *before* the database commit, renaming
them into place after it; so a full disk or a read-only folder stops the command before the
database changes, never after.
"""

from __future__ import annotations

import dataclasses
import enum
import errno
import json
import os
import tempfile
import threading
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from .errors import VelvetError

__all__ = ["atomic_write_bytes", "atomic_write_text", "atomic_write_json", "to_jsonable", "write_config",
           "config_path_for", "OutputError", "check_output_path", "database_files", "describe_os_error",
           "StagedOutputs", "json_bytes", "current_umask"]

#: Longest file name (one path component) on Linux/macOS file systems (ext4, xfs, btrfs, tmpfs, APFS), bytes.
MAX_NAME_BYTES = 255
#: Files SQLite keeps beside a database (WAL mode: -wal and -shm; rollback mode: -journal).
DATABASE_SIDE_FILES = ("-wal", "-shm", "-journal")
#: Mode of a new file before the umask applies (what open(..., "w") uses).
_NEW_FILE_MODE = 0o666

_umask_lock = threading.Lock()


class OutputError(VelvetError):
    """An output path cannot be written (missing or read-only folder, name too long, is a folder, is the database)."""


def current_umask() -> int:
    """The process umask, read without changing it where the kernel tells it (/proc), else set-and-restore."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def describe_os_error(error: OSError) -> str:
    """A one-line reason for a failed file operation, saying what to do."""
    reasons = {
        errno.ENOSPC: "the disk is full; free some space or write elsewhere",
        errno.EDQUOT: "the disk quota is exhausted; free some space or write elsewhere",
        errno.EROFS: "the file system is read-only; write to another folder",
        errno.EACCES: "permission denied; write to a folder you may write to",
        errno.EPERM: "operation not permitted; write to a folder you may write to",
        errno.ENAMETOOLONG: f"a file name is too long (at most {MAX_NAME_BYTES} bytes); use a shorter name",
        errno.ENOTDIR: "a part of the path is a file, not a folder; fix the path",
        errno.EISDIR: "it is a folder; give a file name",
        errno.ENOENT: "no such file or folder; check the path",
        errno.EEXIST: "it already exists",
    }
    reason = reasons.get(error.errno, error.strerror or str(error))
    name = error.filename if error.filename is not None else ""
    return f"{name}: {reason}" if name else reason


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file + fsync + rename); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _write_temporary(path, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return path


def _write_temporary(path: Path, data: bytes) -> Path:
    """``data`` in a new fsynced temporary file beside ``path`` (mode from the umask); returns its path."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:100]}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, _NEW_FILE_MODE & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _unlink_quietly(tmp)
        raise
    return Path(tmp)


def _unlink_quietly(path: str | Path) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass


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


def read_json_file(path: str | Path, *, missing: str) -> Any:
    """The JSON document in ``path``; ConfigError naming the file when it is missing (``"{path}: {missing}"``)
    or is not readable JSON."""
    from .errors import ConfigError

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: {missing}") from None
    except (OSError, json.JSONDecodeError) as error:
        raise ConfigError(f"{path}: not a readable JSON file ({error})") from None


def json_bytes(value: Any, *, indent: int = 2) -> bytes:
    """``value`` (dataclasses and numpy allowed) as the JSON text :func:`atomic_write_json` writes."""
    return (json.dumps(to_jsonable(value), indent=indent) + "\n").encode("utf-8")


def atomic_write_json(path: str | Path, value: Any, *, indent: int = 2) -> Path:
    """Write ``value`` (dataclasses and numpy allowed) as JSON, atomically."""
    return atomic_write_bytes(path, json_bytes(value, indent=indent))


def config_path_for(output_path: str | Path) -> Path:
    """Where :func:`write_config` saves the config of ``output_path``."""
    output_path = Path(output_path)
    if output_path.is_dir():
        return output_path / "config.json"
    return output_path.with_name(output_path.name + ".config.json")


def _config_document(config: Any) -> dict:
    return {"type": type(config).__name__, "config": config}


def write_config(output_path: str | Path, config: Any) -> Path:
    """Save the resolved config next to an output: ``<output>.config.json`` (or inside a folder)."""
    return atomic_write_json(config_path_for(output_path), _config_document(config))


# ------------------------------------------------------------------------------- checks before work


def database_files(db_path: str | Path) -> list[Path]:
    """The database file and the side files SQLite keeps beside it: outputs must never land on them."""
    db_path = Path(db_path)
    return [db_path, *(db_path.with_name(db_path.name + suffix) for suffix in DATABASE_SIDE_FILES)]


def _same_file(a: Path, b: Path) -> bool:
    if os.path.abspath(a) == os.path.abspath(b) or a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)  # hard links, bind mounts
    except OSError:
        return False


def check_output_path(path: str | Path, *, what: str, protected: Iterable[str | Path] = (),
                      protected_what: str = "the model database") -> Path:
    """Refuse, before any work, an output path that cannot be written or would destroy something.

    Checks: every name of the path fits (<= 255 bytes); the nearest existing folder on the way is a
    folder, and a file can be created in it (catches read-only mounts and permissions, also for
    root); the target is not a folder; the target is none of ``protected`` (e.g.
    :func:`database_files`). Missing folders are fine (they are created when writing).

    Args:
        path: the output file.
        what: how the user named it, for the message (e.g. "--report").
        protected: files the output must never replace.
        protected_what: what ``protected`` are, for the message.

    Returns the path. Raises :class:`OutputError`.
    """
    path = Path(path)
    for part in path.parts:
        if len(os.fsencode(part)) > MAX_NAME_BYTES:
            raise OutputError(f"{what} {str(path)[:80]}...: the name {part[:40]!r}... has "
                              f"{len(os.fsencode(part))} bytes, over the file-system limit of {MAX_NAME_BYTES}; "
                              "use a shorter name")
    for guarded in protected:
        if _same_file(path, Path(guarded)):
            raise OutputError(f"{what} {path} is {protected_what} ({guarded}); writing there would destroy it — "
                              "give another output path")
    if path.is_dir():
        raise OutputError(f"{what} {path} is a folder; give a file name (e.g. {path / 'out.json'})")
    if path.is_symlink() and not path.exists():
        raise OutputError(f"{what} {path} is a dangling symbolic link; remove it or give another path")
    folder = path.parent
    while not folder.exists():
        if folder.is_symlink():
            raise OutputError(f"{what} {path}: {folder} is a dangling symbolic link; fix the path")
        folder = folder.parent
    if not folder.is_dir():
        raise OutputError(f"{what} {path}: {folder} is a file, not a folder; fix the path")
    try:
        fd, probe = tempfile.mkstemp(prefix=".velvet-write-check.", dir=folder)
    except OSError as error:
        raise OutputError(f"{what} {path}: cannot create files in {folder}: "
                          f"{describe_os_error(error).split(': ', 1)[-1]}") from None
    os.close(fd)
    _unlink_quietly(probe)
    return path


def check_distinct(paths: dict[str, Path | None]) -> None:
    """Refuse two outputs naming the same file (the second would silently replace the first)."""
    seen: dict[Path, str] = {}
    for what, path in paths.items():
        if path is None:
            continue
        key = Path(os.path.abspath(path))
        if key in seen:
            raise OutputError(f"{what} and {seen[key]} both name {path}; give each output its own file")
        seen[key] = what


class StagedOutputs:
    """Files written beside their targets now, renamed into place by :meth:`commit`.

    Write everything with :meth:`add` before a database commit (a full disk or a read-only folder
    fails here, before the database changes), then :meth:`commit` after it: renames in one folder
    do not need space. Use as a context manager: an exception before ``commit`` removes the
    temporary files. A file whose final content is known only after the database write (e.g. a row
    id) is staged with ``reserve`` spare bytes and finished with :meth:`rewrite`, which overwrites
    the already allocated bytes in place (JSON allows the trailing white space that pads it).
    """

    def __init__(self) -> None:
        self._staged: dict[Path, tuple[Path, int]] = {}

    def __enter__(self) -> "StagedOutputs":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.discard()

    def add(self, path: str | Path, data: bytes, *, reserve: int = 0) -> Path:
        """Write ``data`` (padded with ``reserve`` spaces) to a temporary file beside ``path``."""
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = _write_temporary(path, data + b" " * reserve)
        except OSError as error:
            self.discard()
            raise OutputError(f"cannot write {path}: {describe_os_error(error).split(': ', 1)[-1]}") from None
        self._staged[path] = (tmp, len(data) + reserve)
        return path

    def rewrite(self, path: str | Path, data: bytes) -> None:
        """Replace the staged content of ``path`` in place; ``data`` must fit the reserved size."""
        path = Path(path)
        tmp, size = self._staged[path]
        if len(data) > size:
            raise ValueError(f"{path}: {len(data)} bytes do not fit the {size} reserved")
        with open(tmp, "r+b") as f:
            f.write(data + b" " * (size - len(data)))
            f.flush()
            os.fsync(f.fileno())

    def commit(self) -> list[Path]:
        """Rename every staged file over its target; returns the targets."""
        done = []
        for path, (tmp, _) in list(self._staged.items()):
            try:
                os.replace(tmp, path)
            except OSError as error:
                self.discard()
                raise OutputError(f"cannot write {path}: {describe_os_error(error).split(': ', 1)[-1]}") from None
            del self._staged[path]
            done.append(path)
        return done

    def discard(self) -> None:
        """Remove the temporary files (targets stay untouched)."""
        for tmp, _ in self._staged.values():
            _unlink_quietly(tmp)
        self._staged.clear()
