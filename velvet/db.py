"""The model and grasp database: one SQLite file.

What it holds (one row each, all tied to an object by a foreign key with ON DELETE CASCADE):

- ``objects``: unique name, the mesh as PLY bytes (:meth:`velvet.mesh.Mesh.to_ply_bytes`, float64
  vertices in the object frame, metres), diameter (m), provenance (JSON), creation time (UTC).
- ``scans``: the dataset an object was scanned from, the scan's resolved config and its metrics (JSON).
- ``scan_views``: per scan, the camera pose ``T_object_camera`` of every fused view (the refined pose
  the mesh was fused with), so recognition trains on exactly those poses.
- ``feature_models``: recognition models (``kind`` names the model type, ``data`` is opaque bytes,
  ``format_version`` the layout of those bytes).
- ``grasps``: flavour (``pinch`` | ``envelope``), ``T_object_gripper`` (16 little-endian float64,
  row-major), opening angle ``alpha_rad``, energy (Eq. 1), the SHA-256 of the mesh it was planned on,
  an optional simulated outcome (JSON) and a reference into ``planner_configs``, which stores each
  distinct planner config once.

Objects also carry the SHA-256 of their PLY bytes (``mesh_sha256``: grasps planned on another mesh are
refused) and their symmetries in BOP's form; a scan of a synthetic recording carries the transform from
its object frame to the generator's model frame (``model_name``, ``T_model_object``; evaluation only).

Versions: schema 1 (velvet 0.1) is migrated to 2 in one transaction when a file is opened for writing;
opening a version-1 file read-only migrates it first when the file is writable, else says how.

Durability: the file is in WAL mode with ``synchronous=FULL``; every write is one ``BEGIN IMMEDIATE``
transaction, so a process killed at any point leaves the previous committed state, and readers keep
reading a consistent snapshot while a write is under way. One writer at a time: a second writer waits
at most ``busy_timeout_s`` and then gets a :class:`~velvet.errors.DatabaseError` telling it to retry.

A file is recognised as ours by ``PRAGMA application_id`` (:data:`APPLICATION_ID`) and by the
``meta`` table; its layout version is in the ``schema_version`` table (:data:`SCHEMA_VERSION`).

Usage::

    with ModelDatabase.open("models.db") as db:
        db.store_scan("mug", mesh, dataset="recordings/mug", config=..., metrics=..., provenance=...)
        db.add_grasps("mug", grasps, planner_config=...)
        for grasp in db.grasps("mug", flavour="pinch"):
            ...
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import sqlite3
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from . import __version__
from .errors import DatabaseError
from .fileio import to_jsonable
from .geometry import is_transform
from .mesh import Mesh

__all__ = [
    "ModelDatabase",
    "ObjectRecord",
    "ObjectSummary",
    "ScanRecord",
    "FeatureModelRecord",
    "GraspRecord",
    "RemovedObject",
    "ScanView",
    "ModelAlignment",
    "InvalidRecordError",
    "MeshChangedError",
    "mesh_sha256",
    "validate_symmetries",
    "FLAVOURS",
    "SCHEMA_VERSION",
    "APPLICATION_ID",
    "DEFAULT_BUSY_TIMEOUT_S",
]

log = logging.getLogger(__name__)

#: ``PRAGMA application_id`` of a velvet model database: the ASCII bytes "VLVT" as a big-endian int32.
APPLICATION_ID = int.from_bytes(b"VLVT", "big")
#: Value of ``meta.application`` (a second, human-readable marker next to the application id).
APPLICATION_NAME = "velvet-model-database"
#: Layout version written by this velvet; a file with a higher version is refused (never guessed at).
SCHEMA_VERSION = 2
#: How long a writer waits for another process's write transaction to end before giving up (s).
#: Our writes (a scan, a few hundred grasps) take well under a second; waiting longer would only hide
#: a stuck or long-running writer from the user, who is told to retry.
DEFAULT_BUSY_TIMEOUT_S = 2.0
#: A writer that has waited this long for the lock says so (then waits out the rest of its timeout), seconds.
BUSY_NOTICE_AFTER_S = 1.0
#: Grasp flavours of the Velvet Fingers planner (pinch: fingertip grasp; envelope: power grasp).
FLAVOURS = ("pinch", "envelope")
#: Longest object name: names end up in file names, rerun entity paths and terminal tables.
MAX_NAME_LENGTH = 200
#: Characters refused in names: they would split rerun entity paths (world/objects/<name>) and export paths.
FORBIDDEN_NAME_CHARACTERS = "/\\"
#: At most this many names are listed in an "unknown object" message (the rest are counted).
MAX_LISTED_NAMES = 50
#: Every SQLite 3 file starts with these 16 bytes (https://www.sqlite.org/fileformat.html).
SQLITE_HEADER = b"SQLite format 3\x00"
#: Size of T_object_gripper in the grasps table: 16 float64.
TRANSFORM_BLOB_BYTES = 16 * 8
_TRANSFORM_DTYPE = np.dtype("<f8")

_SCHEMA = f"""
CREATE TABLE meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE schema_version (
    version        INTEGER PRIMARY KEY,
    applied        TEXT NOT NULL,
    velvet_version TEXT NOT NULL
);
CREATE TABLE objects (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE,
    mesh_ply    BLOB NOT NULL,
    n_vertices  INTEGER NOT NULL,
    n_faces     INTEGER NOT NULL,
    diameter_m  REAL NOT NULL,
    provenance  TEXT NOT NULL,
    created     TEXT NOT NULL,
    mesh_sha256 TEXT,
    symmetries  TEXT NOT NULL DEFAULT '{{}}'
);
CREATE TABLE scans (
    id          INTEGER PRIMARY KEY,
    object_id   INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    dataset     TEXT NOT NULL,
    config      TEXT NOT NULL,
    metrics     TEXT NOT NULL,
    provenance  TEXT NOT NULL,
    created     TEXT NOT NULL,
    model_name  TEXT,
    T_model_object BLOB CHECK (T_model_object IS NULL OR length(T_model_object) = {TRANSFORM_BLOB_BYTES})
);
CREATE TABLE scan_views (
    scan_id         INTEGER NOT NULL REFERENCES scans(id) ON DELETE CASCADE,
    frame_index     INTEGER NOT NULL,
    T_object_camera BLOB NOT NULL CHECK (length(T_object_camera) = {TRANSFORM_BLOB_BYTES}),
    PRIMARY KEY (scan_id, frame_index)
);
CREATE INDEX scans_object ON scans(object_id);
CREATE TABLE feature_models (
    id          INTEGER PRIMARY KEY,
    object_id   INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    kind        TEXT NOT NULL,
    data        BLOB NOT NULL,
    config      TEXT NOT NULL,
    created     TEXT NOT NULL,
    format_version INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX feature_models_object ON feature_models(object_id, kind);
CREATE TABLE planner_configs (
    id          INTEGER PRIMARY KEY,
    config      TEXT NOT NULL UNIQUE
);
CREATE TABLE grasps (
    id                INTEGER PRIMARY KEY,
    object_id         INTEGER NOT NULL REFERENCES objects(id) ON DELETE CASCADE,
    flavour           TEXT NOT NULL CHECK (flavour IN ({", ".join(repr(f) for f in FLAVOURS)})),
    T_object_gripper  BLOB NOT NULL CHECK (length(T_object_gripper) = {TRANSFORM_BLOB_BYTES}),
    alpha_rad         REAL NOT NULL,
    energy            REAL NOT NULL,
    planner_config_id INTEGER NOT NULL REFERENCES planner_configs(id),
    created           TEXT NOT NULL,
    mesh_sha256       TEXT,
    outcome           TEXT
);
CREATE INDEX grasps_object ON grasps(object_id, flavour);
"""


#: Schema changes from each version to the next, run in one transaction by :meth:`ModelDatabase._migrate`.
#: Version 2: training-view poses, symmetries, model alignment of synthetic scans, feature-model format
#: versions, grasps bound to the mesh they were planned on (hashes of existing meshes are filled in by
#: the migration; existing grasps are bound to the mesh they were stored with) and simulated outcomes.
_MIGRATIONS = {
    2: [
        "ALTER TABLE objects ADD COLUMN mesh_sha256 TEXT",
        "ALTER TABLE objects ADD COLUMN symmetries TEXT NOT NULL DEFAULT '{}'",
        "ALTER TABLE scans ADD COLUMN model_name TEXT",
        f"ALTER TABLE scans ADD COLUMN T_model_object BLOB CHECK (T_model_object IS NULL OR "
        f"length(T_model_object) = {TRANSFORM_BLOB_BYTES})",
        f"""CREATE TABLE scan_views (
            scan_id         INTEGER NOT NULL REFERENCES scans(id) ON DELETE CASCADE,
            frame_index     INTEGER NOT NULL,
            T_object_camera BLOB NOT NULL CHECK (length(T_object_camera) = {TRANSFORM_BLOB_BYTES}),
            PRIMARY KEY (scan_id, frame_index))""",
        "ALTER TABLE feature_models ADD COLUMN format_version INTEGER NOT NULL DEFAULT 0",
        "ALTER TABLE grasps ADD COLUMN mesh_sha256 TEXT",
        "ALTER TABLE grasps ADD COLUMN outcome TEXT",
    ],
}


def mesh_sha256(ply_bytes: bytes) -> str:
    """Hex SHA-256 of a mesh's stored PLY bytes: the identity a plan is bound to."""
    return hashlib.sha256(bytes(ply_bytes)).hexdigest()


class MeshChangedError(DatabaseError):
    """Grasps planned on a mesh that is no longer the object's stored mesh (it was replaced meanwhile)."""


class InvalidRecordError(DatabaseError, ValueError):
    """A value handed to the database (name, mesh, transform, flavour, JSON field) is not storable."""


# --------------------------------------------------------------------------------------------- records


@dataclass(frozen=True, eq=False)
class GraspRecord:
    """One stored grasp of an object.

    Attributes:
        flavour: ``"pinch"`` or ``"envelope"``.
        T_object_gripper: (4, 4) float64 rigid transform, gripper frame (palm centre, +y approach,
            +x closing direction) to object frame, metres. Stored and returned bit-exact; read-only.
        alpha_rad: finger opening angle alpha of the grasp, radians.
        energy: grasp energy (Eq. 1 of the paper; lower is better), dimensionless.
        id: database row id (None until stored).
        planner_config_id: row id of the planner config that produced it (None until stored);
            :meth:`ModelDatabase.planner_configs` maps ids to configs.
        mesh_sha256: SHA-256 of the mesh the grasp was planned on (None until stored).
        outcome: the simulated closing-and-lift outcome (JSON object), or None if never verified.
    """

    flavour: str
    T_object_gripper: np.ndarray
    alpha_rad: float
    energy: float
    id: int | None = None
    planner_config_id: int | None = None
    mesh_sha256: str | None = None
    outcome: dict | None = None

    def __post_init__(self) -> None:
        if self.flavour not in FLAVOURS:
            raise InvalidRecordError(f"grasp flavour {self.flavour!r} is not one of {', '.join(FLAVOURS)}")
        T = np.array(self.T_object_gripper, dtype=np.float64, copy=True)
        if T.shape != (4, 4) or not is_transform(T):
            raise InvalidRecordError(
                f"grasp T_object_gripper must be a rigid (4, 4) transform (orthonormal rotation, det +1, "
                f"last row 0 0 0 1, finite); got shape {T.shape}: {np.array2string(T, precision=4)}"
            )
        T.setflags(write=False)
        object.__setattr__(self, "T_object_gripper", T)
        for name in ("alpha_rad", "energy"):
            value = getattr(self, name)
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise InvalidRecordError(f"grasp {name} must be a number, got {value!r}") from None
            if not math.isfinite(number):
                raise InvalidRecordError(f"grasp {name} must be finite, got {number}")
            object.__setattr__(self, name, number)


@dataclass(frozen=True, eq=False)
class ObjectRecord:
    """A stored object model.

    Attributes:
        name: unique object name.
        mesh: the model in the object frame (metres).
        diameter_m: largest vertex-to-vertex distance of the mesh, metres.
        provenance: where the model came from (JSON object as stored).
        created: UTC time the object was stored, ISO 8601.
        id: database row id.
        mesh_sha256: SHA-256 of the stored PLY bytes (:func:`mesh_sha256`); grasps are bound to it.
        symmetries: BOP-form symmetries in the object frame (:func:`validate_symmetries`), ``{}`` if none.
    """

    name: str
    mesh: Mesh
    diameter_m: float
    provenance: dict
    created: str
    id: int | None = None
    mesh_sha256: str = ""
    symmetries: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ObjectSummary:
    """One line of :meth:`ModelDatabase.list_objects` (no mesh decoding needed).

    Attributes:
        name, id, diameter_m (m), n_vertices, n_faces, created (UTC ISO 8601): as stored.
        n_scans, n_feature_models: rows referring to the object.
        grasps_by_flavour: number of stored grasps per flavour (every flavour present, 0 if none).
    """

    name: str
    id: int
    diameter_m: float
    n_vertices: int
    n_faces: int
    n_scans: int
    n_feature_models: int
    grasps_by_flavour: dict = field(default_factory=dict)
    created: str = ""

    @property
    def n_grasps(self) -> int:
        return sum(self.grasps_by_flavour.values())


@dataclass(frozen=True, eq=False)
class ScanRecord:
    """A stored scan of an object: the dataset it came from, its resolved config and its metrics (JSON)."""

    id: int
    name: str
    dataset: str
    config: dict
    metrics: dict
    provenance: dict
    created: str


@dataclass(frozen=True, eq=False)
class FeatureModelRecord:
    """A stored recognition model: ``kind`` names the model type, ``data`` its serialised bytes in layout
    ``format_version`` (0 = written before versions were stored)."""

    id: int
    name: str
    kind: str
    data: bytes
    config: dict
    created: str
    format_version: int = 0


@dataclass(frozen=True, eq=False)
class ScanView:
    """One view fused into a scan.

    Attributes:
        frame_index: the frame of the scan's dataset (:attr:`ScanRecord.dataset`).
        T_object_camera: (4, 4) the camera in the object frame, as fused (refined by the tracker where
            accepted), metres.
    """

    frame_index: int
    T_object_camera: np.ndarray


@dataclass(frozen=True, eq=False)
class ModelAlignment:
    """Where a scanned object frame lies in the frame of the model a synthetic recording was made from.

    Attributes:
        model_name: the generator's object (e.g. ``"keg"``: velvet.datasets.synth.objects).
        T_model_object: (4, 4) the scanned object frame in the generator's model frame, metres.
    """

    model_name: str
    T_model_object: np.ndarray


@dataclass(frozen=True)
class RemovedObject:
    """What :meth:`ModelDatabase.remove_object` deleted."""

    name: str
    n_scans: int
    n_feature_models: int
    n_grasps: int


# ------------------------------------------------------------------------------------------ validation


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="microseconds")


def validate_name(name: Any, *, what: str = "object name") -> str:
    """Return ``name`` if it is a storable name (non-empty printable text), else raise InvalidRecordError."""
    if not isinstance(name, str):
        raise InvalidRecordError(f"{what} must be text, got {type(name).__name__} {name!r}")
    if not name or not name.strip():
        raise InvalidRecordError(f"{what} must not be empty; give the object a name, e.g. 'mug'")
    if name != name.strip():
        raise InvalidRecordError(f"{what} {name!r} starts or ends with white space; strip it")
    if not name.isprintable():
        raise InvalidRecordError(f"{what} {name!r} contains non-printable characters; use plain text")
    bad = sorted(set(name) & set(FORBIDDEN_NAME_CHARACTERS))
    if bad:
        raise InvalidRecordError(
            f"{what} {name!r} contains {' '.join(bad)}, which would split rerun entity paths and file "
            "names; use e.g. '-' or '_' instead"
        )
    if len(name) > MAX_NAME_LENGTH:
        raise InvalidRecordError(f"{what} {name[:40]!r}... has {len(name)} characters; at most {MAX_NAME_LENGTH}")
    return name


def _validate_mesh(mesh: Any, name: str) -> Mesh:
    if not isinstance(mesh, Mesh):
        raise InvalidRecordError(f"mesh of {name!r} must be a velvet.mesh.Mesh, got {type(mesh).__name__}")
    if len(mesh.vertices) == 0 or len(mesh.faces) == 0:
        raise InvalidRecordError(
            f"mesh of {name!r} is empty ({len(mesh.vertices)} vertices, {len(mesh.faces)} faces); "
            "nothing to store — check the reconstruction"
        )
    if not np.all(np.isfinite(mesh.vertices)):
        bad = int((~np.isfinite(mesh.vertices)).any(axis=1).sum())
        raise InvalidRecordError(
            f"mesh of {name!r} has {bad} vertices with NaN or infinite coordinates; clean it first")
    return mesh


def _transform_arg(T: Any, *, what: str) -> np.ndarray:
    array = np.array(T, dtype=np.float64, copy=True) if T is not None else None
    if array is None or array.shape != (4, 4) or not is_transform(array):
        shape = None if array is None else array.shape
        raise InvalidRecordError(f"{what} must be a rigid (4, 4) transform, got shape {shape}")
    return array


def validate_symmetries(symmetries: Any, *, what: str = "symmetries") -> dict:
    """Check BOP-form symmetries and return them as a plain dict.

    Form (object frame, metres)::

        {"symmetries_continuous": [{"axis": [x, y, z], "offset": [x, y, z]}, ...],
         "symmetries_discrete": [[16 floats: a row-major rigid 4x4], ...]}

    Either key may be missing; ``{}`` means no symmetry. Axes are normalised.
    """
    if not isinstance(symmetries, Mapping):
        raise InvalidRecordError(f"{what} must be a JSON object with symmetries_continuous/_discrete, "
                                 f"got {type(symmetries).__name__}")
    unknown = set(symmetries) - {"symmetries_continuous", "symmetries_discrete"}
    if unknown:
        raise InvalidRecordError(f"{what}: unknown key(s) {', '.join(sorted(map(str, unknown)))}; "
                                 "use symmetries_continuous and symmetries_discrete (BOP's models_info form)")
    out: dict = {}
    continuous = []
    for i, entry in enumerate(symmetries.get("symmetries_continuous", []) or []):
        try:
            axis = np.asarray(entry["axis"], dtype=float).reshape(3)
            offset = np.asarray(entry.get("offset", [0.0, 0.0, 0.0]), dtype=float).reshape(3)
        except (KeyError, TypeError, ValueError, AttributeError):
            raise InvalidRecordError(f"{what}: symmetries_continuous[{i}] needs 'axis' (3 numbers) and an optional "
                                     f"'offset' (3 numbers, metres), got {entry!r}") from None
        norm = float(np.linalg.norm(axis))
        if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(offset)) and norm > 0):
            raise InvalidRecordError(f"{what}: symmetries_continuous[{i}] axis must be finite and non-zero, "
                                     f"got {axis.tolist()}")
        continuous.append({"axis": (axis / norm).tolist(), "offset": offset.tolist()})
    discrete = []
    for i, entry in enumerate(symmetries.get("symmetries_discrete", []) or []):
        try:
            T = np.asarray(entry, dtype=float).reshape(4, 4)
        except (TypeError, ValueError):
            raise InvalidRecordError(f"{what}: symmetries_discrete[{i}] must be 16 numbers (row-major 4x4)") from None
        if not is_transform(T):
            raise InvalidRecordError(f"{what}: symmetries_discrete[{i}] is not a rigid transform")
        discrete.append(T.reshape(-1).tolist())
    if continuous:
        out["symmetries_continuous"] = continuous
    if discrete:
        out["symmetries_discrete"] = discrete
    return out


def _to_json(value: Any, *, what: str) -> str:
    """Canonical JSON text (sorted keys, no spaces) of a mapping; numpy and dataclasses allowed."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = to_jsonable(value)
    if not isinstance(value, Mapping):
        raise InvalidRecordError(f"{what} must be a dict (or dataclass), got {type(value).__name__}")
    try:
        return json.dumps(to_jsonable(dict(value)), sort_keys=True, separators=(",", ":"), allow_nan=False)
    except (TypeError, ValueError) as error:
        raise InvalidRecordError(
            f"{what} is not JSON-serialisable ({error}); pass plain numbers, text, lists and dicts") from None


def _transform_to_blob(T: np.ndarray) -> bytes:
    return np.ascontiguousarray(T, dtype=_TRANSFORM_DTYPE).tobytes()


def _transform_from_blob(blob: bytes) -> np.ndarray:
    T = np.frombuffer(blob, dtype=_TRANSFORM_DTYPE).reshape(4, 4).astype(np.float64)
    T.setflags(write=False)
    return T


# -------------------------------------------------------------------------------------------- database


def _is_busy(error: sqlite3.Error) -> bool:
    code = getattr(error, "sqlite_errorcode", None)
    if code is not None:
        return code & 0xFF in (sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED)
    return "locked" in str(error) or "busy" in str(error)


class ModelDatabase:
    """The model & grasp database in one SQLite file. Open with :meth:`open`; use as a context manager.

    Not thread-safe (one connection); open one per process or thread. Every public method is one
    transaction: writes are atomic, reads see one consistent snapshot.
    """

    def __init__(self, connection: sqlite3.Connection, path: Path, *, readonly: bool, busy_timeout_s: float):
        """Use :meth:`open`."""
        self._conn = connection
        self.path = path
        self.readonly = readonly
        self.busy_timeout_s = busy_timeout_s

    # ---------------------------------------------------------------------------------------- opening

    @classmethod
    def open(
        cls,
        path: str | Path,
        *,
        create: bool = True,
        readonly: bool = False,
        busy_timeout_s: float = DEFAULT_BUSY_TIMEOUT_S,
    ) -> "ModelDatabase":
        """Open (or with ``create``, create) the database at ``path``.

        Args:
            path: the SQLite file.
            create: create a new database when ``path`` does not exist (never when ``readonly``).
            readonly: open for reading only; writes then raise DatabaseError.
            busy_timeout_s: how long a write waits for another process's write to end, seconds.

        Raises:
            DatabaseError: the file is missing (and not to be created), not an SQLite file, not a velvet
                database, written by a newer velvet, or damaged.
        """
        path = Path(path)
        if not (isinstance(busy_timeout_s, (int, float)) and math.isfinite(busy_timeout_s) and busy_timeout_s >= 0):
            raise DatabaseError(
                f"{path}: busy_timeout_s must be a finite number of seconds >= 0, got {busy_timeout_s!r}")
        if path.is_dir():
            raise DatabaseError(f"{path} is a folder, not a model database file; pass the .db file inside it")
        if not path.exists():
            if readonly or not create:
                raise DatabaseError(
                    f"{path}: no such model database; check the path (objects are added with "
                    f"`velvet scan DATASET --name NAME --db {path}`)"
                )
            if not path.parent.is_dir():
                raise DatabaseError(
                    f"{path}: folder {path.parent} does not exist; create it first or pick another path")
        else:
            cls._check_header(path)
            if not readonly and cls._on_readonly_file_system(path):
                raise DatabaseError(f"{path} is on a read-only file system: velvet can read it (db list/show/export) "
                                    "but not change it; copy it to a writable folder first")
        try:
            if readonly:
                connection = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro{cls._immutable_flag(path)}",
                                             uri=True, timeout=busy_timeout_s, isolation_level=None)
            else:
                connection = sqlite3.connect(str(path), timeout=busy_timeout_s, isolation_level=None)
        except sqlite3.Error as error:
            raise DatabaseError(
                f"{path}: cannot open the database ({error}); check the path and its permissions") from None
        db = cls(connection, path, readonly=readonly, busy_timeout_s=float(busy_timeout_s))
        try:
            db._prepare(create=create)
        except BaseException:
            connection.close()
            raise
        return db

    @staticmethod
    def _on_readonly_file_system(path: Path) -> bool:
        try:
            return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
        except (OSError, AttributeError):  # no statvfs (Windows): SQLite's own errors apply
            return False

    @staticmethod
    def _immutable_flag(path: Path) -> str:
        """``&immutable=1`` for a database on a read-only file system (a CD, a read-only mount, a snapshot).

        SQLite needs a -shm file beside a WAL database even to read it, which it cannot create there;
        nothing can change such a file, so it is read as immutable. A leftover -wal (changes not yet
        checkpointed) would then be ignored, so that case is refused instead of read stale.
        """
        if not ModelDatabase._on_readonly_file_system(path):
            return ""
        wal = path.with_name(path.name + "-wal")
        if wal.exists() and wal.stat().st_size > 0:
            raise DatabaseError(f"{path}: on a read-only file system with unsaved changes in {wal.name}; open it once "
                                "where it is writable (any velvet db command) so SQLite folds them in, then copy it")
        return "&immutable=1"

    @staticmethod
    def _check_header(path: Path) -> None:
        try:
            with open(path, "rb") as f:
                header = f.read(len(SQLITE_HEADER))
        except OSError as error:
            raise DatabaseError(f"{path}: cannot read the file ({error.strerror}); check its permissions") from None
        if header and header != SQLITE_HEADER:
            raise DatabaseError(
                f"{path} is not an SQLite database, so not a velvet model database; pass the right --db file "
                "(or a new path to create one)"
            )

    def _prepare(self, *, create: bool) -> None:
        conn = self._conn
        try:
            conn.execute("PRAGMA foreign_keys = ON")
            conn.execute("PRAGMA synchronous = FULL")
            conn.execute(f"PRAGMA busy_timeout = {int(round(self.busy_timeout_s * 1000))}")
            application_id = conn.execute("PRAGMA application_id").fetchone()[0]
            tables = [row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        except sqlite3.DatabaseError as error:
            raise self._error(error, "open it") from None
        if application_id == 0 and not tables:
            if self.readonly or not create:
                raise DatabaseError(f"{self.path} is an empty SQLite file, not a velvet model database yet; "
                                    "open it for writing (e.g. `velvet scan ... --db`) to initialise it")
            self._initialise()
        elif application_id != APPLICATION_ID:
            shown = ", ".join(sorted(tables)[:10]) or "none"
            raise DatabaseError(
                f"{self.path} is an SQLite database but not a velvet model database (application_id "
                f"{application_id:#x}, expected {APPLICATION_ID:#x}; tables: {shown}); pass the right --db "
                "file, or a new path to create one"
            )
        self._check_version()
        if not self.readonly:
            try:
                mode = conn.execute("PRAGMA journal_mode").fetchone()[0]
                if mode.lower() != "wal":
                    mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
            except sqlite3.DatabaseError as error:
                raise self._error(error, "switch it to WAL mode") from None
            if mode.lower() != "wal":
                raise DatabaseError(f"{self.path}: cannot switch to WAL journaling (got {mode!r}); "
                                    "close other programs using the file and retry")

    def _initialise(self) -> None:
        """Create the schema in one transaction (a crash leaves the empty file, initialised next time)."""
        conn = self._conn
        try:
            mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        except sqlite3.DatabaseError as error:
            raise self._error(error, "initialise it") from None
        if mode.lower() != "wal":
            raise DatabaseError(
                f"{self.path}: cannot use WAL journaling (got {mode!r}); put the database on a local disk")
        with self._write("initialise it") as conn:
            # Another process may have initialised the file between our check and the write lock.
            if conn.execute("PRAGMA application_id").fetchone()[0] == APPLICATION_ID:
                return
            if conn.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]:
                raise DatabaseError(f"{self.path}: another program created tables in this file while velvet was "
                                    "initialising it; it is not a velvet model database — pick another path")
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    conn.execute(statement)
            conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            now = _now()
            conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)",
                             [("application", APPLICATION_NAME), ("created", now),
                              ("created_by", f"velvet {__version__}")])
            conn.execute("INSERT INTO schema_version (version, applied, velvet_version) VALUES (?, ?, ?)",
                         (SCHEMA_VERSION, now, __version__))
        log.info("created model database %s (schema version %d)", self.path, SCHEMA_VERSION)

    def _check_version(self) -> None:
        with self._read() as conn:
            tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            missing = sorted({"meta", "schema_version"} - tables)
            if missing:
                raise DatabaseError(f"{self.path} carries velvet's application id but lacks the table(s) "
                                    f"{', '.join(missing)}; it is damaged or not ours — restore it from a backup "
                                    "or pick another path")
            marker = conn.execute("SELECT value FROM meta WHERE key = 'application'").fetchone()
            version = conn.execute("SELECT max(version) FROM schema_version").fetchone()[0]
        if marker is None or marker[0] != APPLICATION_NAME:
            raise DatabaseError(f"{self.path}: meta table does not mark a velvet model database "
                                f"(application = {None if marker is None else marker[0]!r}); "
                                "pass the right --db file")
        if version is None:
            raise DatabaseError(
                f"{self.path}: schema_version table is empty; the file is damaged — restore it from a backup")
        if version > SCHEMA_VERSION:
            raise DatabaseError(
                f"{self.path}: schema version {version} was written by a newer velvet (this velvet {__version__} "
                f"reads up to version {SCHEMA_VERSION}); upgrade velvet (pip install -U velvet-grasp)"
            )
        if version < SCHEMA_VERSION:
            self._migrate(int(version))
            version = SCHEMA_VERSION
        self.schema_version = int(version)

    def _migrate(self, version: int) -> None:
        """Bring a file of schema ``version`` up to :data:`SCHEMA_VERSION` in one transaction.

        A read-only open migrates through a short-lived writable connection (the file must be writable);
        a crash mid-way leaves the old version, migrated again next time.
        """
        if self.readonly:
            import os

            if not os.access(self.path, os.W_OK) or not os.access(self.path.parent, os.W_OK):
                raise DatabaseError(
                    f"{self.path}: schema version {version} was written by an older velvet and must be upgraded to "
                    f"{SCHEMA_VERSION} once, which needs write access to the file and its folder; copy it somewhere "
                    "writable, or run any writing velvet command on it (e.g. `velvet db list`) where it is writable")
            writer = ModelDatabase.open(self.path, create=False, readonly=False, busy_timeout_s=self.busy_timeout_s)
            writer.close()
            return
        with self._write(f"upgrade it from schema version {version} to {SCHEMA_VERSION}") as conn:
            current = conn.execute("SELECT max(version) FROM schema_version").fetchone()[0]
            for target in range(current + 1, SCHEMA_VERSION + 1):
                for statement in _MIGRATIONS[target]:
                    conn.execute(statement)
                if target == 2:
                    rows = conn.execute("SELECT id, mesh_ply FROM objects").fetchall()
                    conn.executemany("UPDATE objects SET mesh_sha256 = ? WHERE id = ?",
                                     [(mesh_sha256(ply), object_id) for object_id, ply in rows])
                    conn.execute("UPDATE grasps SET mesh_sha256 = "
                                 "(SELECT o.mesh_sha256 FROM objects o WHERE o.id = grasps.object_id)")
                conn.execute("INSERT INTO schema_version (version, applied, velvet_version) VALUES (?, ?, ?)",
                             (target, _now(), __version__))
                log.info("upgraded model database %s to schema version %d", self.path, target)

    # --------------------------------------------------------------------------------- transactions

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "ModelDatabase":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ModelDatabase({str(self.path)!r}, readonly={self.readonly})"

    def _connection(self) -> sqlite3.Connection:
        if self._conn is None:
            raise DatabaseError(f"{self.path}: the database was closed; open it again with ModelDatabase.open")
        return self._conn

    def _error(self, error: sqlite3.Error, doing: str) -> DatabaseError:
        text = str(error)
        if isinstance(error, sqlite3.OperationalError) and _is_busy(error):
            return DatabaseError(
                f"{self.path}: another process is writing to this database (waited {self.busy_timeout_s:g} s "
                f"to {doing}); retry when it has finished, or wait longer with --busy-timeout SECONDS"
            )
        if "not a database" in text:
            return DatabaseError(
                f"{self.path} is not an SQLite database, so not a velvet model database; pass the right --db file")
        if "malformed" in text or "corrupt" in text:
            return DatabaseError(f"{self.path} is damaged ({text}); restore it from a backup")
        if "readonly" in text or "read-only" in text:
            return DatabaseError(
                f"{self.path}: cannot {doing}: the file is read-only ({text}); check its permissions")
        return DatabaseError(f"{self.path}: cannot {doing} ({text})")

    def _begin_immediate(self, conn: sqlite3.Connection, doing: str) -> None:
        """Take the write lock; when another process holds it, say so and wait up to ``busy_timeout_s``."""
        first_wait_s = min(self.busy_timeout_s, BUSY_NOTICE_AFTER_S)
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(round(first_wait_s * 1000))}")
            try:
                conn.execute("BEGIN IMMEDIATE")
                return
            except sqlite3.OperationalError as error:
                if not _is_busy(error) or self.busy_timeout_s <= first_wait_s:
                    raise
            log.warning("%s: another process is writing to the database; waiting up to %g s more to %s "
                        "(--busy-timeout changes the wait)", self.path, self.busy_timeout_s - first_wait_s, doing)
            conn.execute(f"PRAGMA busy_timeout = {int(round((self.busy_timeout_s - first_wait_s) * 1000))}")
            conn.execute("BEGIN IMMEDIATE")
        except sqlite3.Error as error:
            raise self._error(error, doing) from None
        finally:
            conn.execute(f"PRAGMA busy_timeout = {int(round(self.busy_timeout_s * 1000))}")

    @contextmanager
    def _write(self, doing: str) -> Iterator[sqlite3.Connection]:
        """One write transaction (BEGIN IMMEDIATE ... COMMIT); rolled back on any exception."""
        conn = self._connection()
        if self.readonly:
            raise DatabaseError(f"{self.path} was opened read-only; cannot {doing} (open it with readonly=False)")
        self._begin_immediate(conn, doing)
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException as error:
            if conn.in_transaction:
                conn.execute("ROLLBACK")
            if isinstance(error, sqlite3.Error):
                raise self._error(error, doing) from None
            raise

    @contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        """One read transaction: every query inside sees the same snapshot."""
        conn = self._connection()
        try:
            conn.execute("BEGIN")
            try:
                yield conn
            finally:
                if conn.in_transaction:
                    conn.execute("COMMIT")
        except sqlite3.Error as error:
            raise self._error(error, "read it") from None

    def _object_id(self, conn: sqlite3.Connection, name: str) -> int:
        row = conn.execute("SELECT id FROM objects WHERE name = ?", (name,)).fetchone()
        if row is not None:
            return row[0]
        names = [r[0] for r in conn.execute("SELECT name FROM objects ORDER BY name")]
        if not names:
            there = "the database is empty (add objects with `velvet scan DATASET --name NAME --db DB`)"
        else:
            listed = ", ".join(repr(n) for n in names[:MAX_LISTED_NAMES])
            more = f" and {len(names) - MAX_LISTED_NAMES} more" if len(names) > MAX_LISTED_NAMES else ""
            there = f"objects there: {listed}{more}"
        raise DatabaseError(f"{self.path}: no object named {name!r}; {there}")

    # ------------------------------------------------------------------------------------------ writes

    def _insert_object(self, conn: sqlite3.Connection, name: str, mesh: Mesh, provenance_json: str,
                       *, replace: bool, symmetries: dict | None = None) -> int:
        existing = conn.execute("SELECT id FROM objects WHERE name = ?", (name,)).fetchone()
        if existing is not None:
            if not replace:
                raise DatabaseError(
                    f"{self.path}: an object named {name!r} is already there; pick another name, or replace it "
                    "(replace=True / --replace; this drops its scans, feature models and grasps)"
                )
            removed = self._delete_object(conn, existing[0], name)
            log.info("replacing %s in %s (dropping %d scans, %d feature models, %d grasps)",
                     name, self.path, removed.n_scans, removed.n_feature_models, removed.n_grasps)
        ply = mesh.to_ply_bytes()
        cursor = conn.execute(
            "INSERT INTO objects (name, mesh_ply, n_vertices, n_faces, diameter_m, provenance, created, mesh_sha256, "
            "symmetries) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (name, ply, len(mesh.vertices), len(mesh.faces), mesh.diameter(), provenance_json, _now(),
             mesh_sha256(ply), json.dumps(symmetries or {})),
        )
        return int(cursor.lastrowid)

    def add_object(self, name: str, mesh: Mesh, *, provenance: Mapping, replace: bool = False,
                   symmetries: Mapping | None = None) -> int:
        """Store an object model; returns its id.

        Args:
            name: unique object name (printable, no path separators).
            mesh: non-empty mesh in the object frame, metres, finite.
            provenance: JSON-able dict saying where the model came from.
            replace: replace an existing object of that name (its scans, feature models and grasps
                go with it, since they refer to the old mesh); otherwise a duplicate name is an error.
            symmetries: BOP-form symmetries in the object frame (:func:`validate_symmetries`).
        """
        name = validate_name(name)
        mesh = _validate_mesh(mesh, name)
        provenance_json = _to_json(provenance, what=f"provenance of {name!r}")
        sym = validate_symmetries(symmetries or {}, what=f"symmetries of {name!r}")
        with self._write(f"add object {name!r}") as conn:
            return self._insert_object(conn, name, mesh, provenance_json, replace=replace, symmetries=sym)

    def store_scan(self, name: str, mesh: Mesh, *, dataset: str, config: Mapping, metrics: Mapping,
                   provenance: Mapping, replace: bool = False,
                   view_poses: Mapping[int, np.ndarray] | None = None,
                   model_alignment: ModelAlignment | None = None,
                   symmetries: Mapping | None = None) -> int:
        """Store a scanned object and its scan row in one transaction; returns the scan id.

        Args:
            name, mesh, provenance, replace, symmetries: as in :meth:`add_object`.
            dataset: the dataset the object was scanned from (path or identifier).
            config: the scan's resolved config (JSON-able dict or dataclass).
            metrics: the scan's measured metrics (JSON-able dict).
            view_poses: frame index -> (4, 4) ``T_object_camera`` of every fused view, as fused.
            model_alignment: for synthetic recordings, the object frame in the generator's model frame
                (evaluation only; never used by the pipeline).
        """
        name = validate_name(name)
        mesh = _validate_mesh(mesh, name)
        if not isinstance(dataset, (str, Path)) or not str(dataset):
            raise InvalidRecordError(f"scan dataset of {name!r} must be a non-empty path or text, got {dataset!r}")
        provenance_json = _to_json(provenance, what=f"provenance of {name!r}")
        config_json = _to_json(config, what=f"scan config of {name!r}")
        metrics_json = _to_json(metrics, what=f"scan metrics of {name!r}")
        sym = validate_symmetries(symmetries or {}, what=f"symmetries of {name!r}")
        views = []
        for index, T in sorted((view_poses or {}).items()):
            if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
                raise InvalidRecordError(f"scan view of {name!r}: frame index must be an integer >= 0, got {index!r}")
            views.append((int(index), _transform_to_blob(_transform_arg(T, what=f"T_object_camera of view {index}"))))
        alignment = (None, None)
        if model_alignment is not None:
            model_name = validate_name(model_alignment.model_name, what="model name of the alignment")
            alignment = (model_name, _transform_to_blob(_transform_arg(model_alignment.T_model_object,
                                                                       what="T_model_object")))
        with self._write(f"store the scan of {name!r}") as conn:
            object_id = self._insert_object(conn, name, mesh, provenance_json, replace=replace, symmetries=sym)
            cursor = conn.execute(
                "INSERT INTO scans (object_id, dataset, config, metrics, provenance, created, model_name, "
                "T_model_object) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (object_id, str(dataset), config_json, metrics_json, provenance_json, _now(), *alignment),
            )
            scan_id = int(cursor.lastrowid)
            conn.executemany("INSERT INTO scan_views (scan_id, frame_index, T_object_camera) VALUES (?, ?, ?)",
                             [(scan_id, index, blob) for index, blob in views])
            return scan_id

    def set_symmetries(self, name: str, symmetries: Mapping) -> None:
        """Set the BOP-form symmetries of object ``name`` (object frame; ``{}`` clears them)."""
        name = validate_name(name)
        sym = validate_symmetries(symmetries, what=f"symmetries of {name!r}")
        with self._write(f"set the symmetries of {name!r}") as conn:
            object_id = self._object_id(conn, name)
            conn.execute("UPDATE objects SET symmetries = ? WHERE id = ?", (json.dumps(sym), object_id))

    def set_grasp_outcomes(self, name: str, outcomes: Mapping[int, Mapping]) -> None:
        """Store simulated outcomes (JSON objects) of grasps of ``name`` by grasp id, in one transaction.

        An id that is not a grasp of ``name`` aborts the whole update.
        """
        name = validate_name(name)
        rows = [(_to_json(outcome, what=f"outcome of grasp {grasp_id}"), int(grasp_id))
                for grasp_id, outcome in outcomes.items()]
        with self._write(f"store {len(rows)} grasp outcomes of {name!r}") as conn:
            object_id = self._object_id(conn, name)
            for outcome_json, grasp_id in rows:
                cursor = conn.execute("UPDATE grasps SET outcome = ? WHERE id = ? AND object_id = ?",
                                      (outcome_json, grasp_id, object_id))
                if cursor.rowcount != 1:
                    raise InvalidRecordError(f"{self.path}: grasp id {grasp_id} is not a grasp of {name!r}; "
                                             "nothing was stored (re-read the grasps with `velvet db show`)")

    def add_feature_model(self, name: str, *, kind: str, data: bytes, config: Mapping, replace: bool = True,
                          format_version: int = 0) -> int:
        """Store a recognition model of object ``name``; returns its id.

        Args:
            kind: model type (non-empty printable name, e.g. ``"feature_graph"``).
            data: the serialised model.
            config: the training config (JSON-able).
            replace: drop the object's existing models of the same ``kind`` in the same transaction
                (re-training replaces); with False, models accumulate.
            format_version: layout version of ``data`` (readers refuse versions they do not know).
        """
        if isinstance(format_version, bool) or not isinstance(format_version, (int, np.integer)) or format_version < 0:
            raise InvalidRecordError(f"feature model format_version must be an integer >= 0, got {format_version!r}")
        name = validate_name(name)
        kind = validate_name(kind, what="feature model kind")
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise InvalidRecordError(f"feature model data of {name!r} must be bytes, got {type(data).__name__}")
        config_json = _to_json(config, what=f"feature model config of {name!r}")
        with self._write(f"add a {kind!r} feature model to {name!r}") as conn:
            object_id = self._object_id(conn, name)
            if replace:
                conn.execute("DELETE FROM feature_models WHERE object_id = ? AND kind = ?", (object_id, kind))
            cursor = conn.execute(
                "INSERT INTO feature_models (object_id, kind, data, config, created, format_version) "
                "VALUES (?, ?, ?, ?, ?, ?)",
                (object_id, kind, bytes(data), config_json, _now(), int(format_version)),
            )
            return int(cursor.lastrowid)

    def add_grasps(self, name: str, grasps: Sequence[GraspRecord], *, planner_config: Mapping,
                   replace: bool = True, flavours: Iterable[str] | None = None,
                   mesh_sha256: str | None = None) -> list[int]:
        """Store grasps of object ``name`` planned with ``planner_config``; returns their ids in order.

        Args:
            grasps: the grasps (their ``id``/``planner_config_id`` are ignored; new rows are made).
            planner_config: the planner's resolved config (JSON-able dict or dataclass), stored once
                and shared by every grasp planned with the same config.
            replace: first delete the object's stored grasps of the flavours in ``flavours`` — in the
                same transaction, so readers see the old set or the new one, never a mix.
            flavours: flavours to replace (default: the flavours present in ``grasps``); pass both to
                clear a flavour for which the planner found nothing.
            mesh_sha256: the :attr:`ObjectRecord.mesh_sha256` of the mesh the grasps were planned on. If the
                object's mesh has changed since (e.g. ``velvet scan --replace`` ran meanwhile), nothing is
                stored and :class:`MeshChangedError` says so. None binds the grasps to the current mesh unchecked.
        """
        name = validate_name(name)
        grasps = list(grasps)
        for i, grasp in enumerate(grasps):
            if not isinstance(grasp, GraspRecord):
                raise InvalidRecordError(f"grasp {i} of {name!r} must be a GraspRecord, got {type(grasp).__name__}")
        replaced = sorted({g.flavour for g in grasps} if flavours is None else set(flavours))
        for flavour in replaced:
            if flavour not in FLAVOURS:
                raise InvalidRecordError(f"grasp flavour {flavour!r} is not one of {', '.join(FLAVOURS)}")
        config_json = _to_json(planner_config, what=f"planner config of {name!r}")
        with self._write(f"add {len(grasps)} grasps to {name!r}") as conn:
            object_id = self._object_id(conn, name)
            current_sha = conn.execute("SELECT mesh_sha256 FROM objects WHERE id = ?", (object_id,)).fetchone()[0]
            if mesh_sha256 is not None and mesh_sha256 != current_sha:
                raise MeshChangedError(
                    f"{self.path}: the mesh of {name!r} changed while its grasps were planned (planned on mesh "
                    f"{str(mesh_sha256)[:12]}, stored mesh is now {str(current_sha)[:12]}, e.g. after "
                    "`velvet scan --replace`); nothing was stored — plan again on the new mesh")
            if replace and replaced:
                conn.execute(
                    f"DELETE FROM grasps WHERE object_id = ? AND flavour IN ({', '.join('?' * len(replaced))})",
                    (object_id, *replaced),
                )
            conn.execute("INSERT OR IGNORE INTO planner_configs (config) VALUES (?)", (config_json,))
            config_id = conn.execute("SELECT id FROM planner_configs WHERE config = ?", (config_json,)).fetchone()[0]
            now = _now()
            ids = []
            for grasp in grasps:
                cursor = conn.execute(
                    "INSERT INTO grasps (object_id, flavour, T_object_gripper, alpha_rad, energy, planner_config_id, "
                    "created, mesh_sha256, outcome) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (object_id, grasp.flavour, _transform_to_blob(grasp.T_object_gripper), grasp.alpha_rad,
                     grasp.energy, config_id, now, current_sha,
                     None if grasp.outcome is None else _to_json(grasp.outcome, what="grasp outcome")),
                )
                ids.append(int(cursor.lastrowid))
            self._collect_planner_configs(conn)
            return ids

    @staticmethod
    def _collect_planner_configs(conn: sqlite3.Connection) -> None:
        conn.execute("DELETE FROM planner_configs WHERE id NOT IN (SELECT DISTINCT planner_config_id FROM grasps)")

    def _delete_object(self, conn: sqlite3.Connection, object_id: int, name: str) -> RemovedObject:
        counts = [conn.execute(f"SELECT count(*) FROM {table} WHERE object_id = ?", (object_id,)).fetchone()[0]
                  for table in ("scans", "feature_models", "grasps")]
        conn.execute("DELETE FROM objects WHERE id = ?", (object_id,))  # cascades to scans, features, grasps
        self._collect_planner_configs(conn)
        return RemovedObject(name, *counts)

    def remove_objects(self, names: Sequence[str]) -> list[RemovedObject]:
        """Remove several objects (with their scans, feature models, grasps) in one transaction.

        Any unknown name aborts the whole removal (nothing is removed).
        """
        names = [validate_name(n) for n in names]
        with self._write(f"remove {', '.join(map(repr, names))}") as conn:
            ids = [self._object_id(conn, n) for n in names]
            removed = []
            for object_id, n in dict(zip(ids, names)).items():
                removed.append(self._delete_object(conn, object_id, n))
            return removed

    def remove_object(self, name: str) -> RemovedObject:
        """Remove one object with its scans, feature models and grasps; returns what was removed."""
        return self.remove_objects([name])[0]

    # ------------------------------------------------------------------------------------------- reads

    def has_object(self, name: str) -> bool:
        with self._read() as conn:
            return conn.execute("SELECT 1 FROM objects WHERE name = ?", (name,)).fetchone() is not None

    def object_names(self) -> list[str]:
        """Names of every object, sorted."""
        with self._read() as conn:
            return [row[0] for row in conn.execute("SELECT name FROM objects ORDER BY name")]

    def list_objects(self) -> list[ObjectSummary]:
        """A summary of every object (sorted by name) with counts of its scans, feature models and grasps."""
        flavour_columns = ", ".join(
            f"(SELECT count(*) FROM grasps g WHERE g.object_id = o.id AND g.flavour = '{f}')" for f in FLAVOURS
        )
        query = (
            "SELECT o.id, o.name, o.diameter_m, o.n_vertices, o.n_faces, o.created, "
            "(SELECT count(*) FROM scans s WHERE s.object_id = o.id), "
            "(SELECT count(*) FROM feature_models f WHERE f.object_id = o.id), "
            f"{flavour_columns} FROM objects o ORDER BY o.name"
        )
        with self._read() as conn:
            rows = conn.execute(query).fetchall()
        return [
            ObjectSummary(name=row[1], id=row[0], diameter_m=row[2], n_vertices=row[3], n_faces=row[4],
                          created=row[5], n_scans=row[6], n_feature_models=row[7],
                          grasps_by_flavour=dict(zip(FLAVOURS, row[8:])))
            for row in rows
        ]

    def mesh_ply_bytes(self, name: str) -> bytes:
        """The stored PLY bytes of an object's mesh, exactly as written."""
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            return conn.execute("SELECT mesh_ply FROM objects WHERE id = ?", (object_id,)).fetchone()[0]

    def get_object(self, name: str) -> ObjectRecord:
        """The stored object ``name`` (unknown name: DatabaseError listing the names there)."""
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            mesh_ply, diameter_m, provenance, created, sha, symmetries = conn.execute(
                "SELECT mesh_ply, diameter_m, provenance, created, mesh_sha256, symmetries FROM objects WHERE id = ?",
                (object_id,)
            ).fetchone()
        try:
            mesh = Mesh.from_ply_bytes(mesh_ply)
        except Exception as error:  # trimesh raises many types on a bad file
            raise DatabaseError(f"{self.path}: the mesh of {name!r} cannot be decoded ({error}); the entry is "
                                f"damaged — re-scan the object or remove it") from None
        return ObjectRecord(name=name, mesh=mesh, diameter_m=float(diameter_m),
                            provenance=self._json_field(provenance, name, "provenance"), created=created,
                            id=object_id, mesh_sha256=sha or mesh_sha256(mesh_ply),
                            symmetries=self._json_field(symmetries, name, "symmetries"))

    def _json_field(self, text: str | None, name: str, field_name: str):
        """A stored JSON field, or DatabaseError naming the object and field when it is damaged."""
        if text is None:
            return None
        try:
            return json.loads(text)
        except (TypeError, ValueError) as error:
            raise DatabaseError(f"{self.path}: the stored {field_name} of {name!r} is damaged ({error}); "
                                "restore the database from a backup or re-create the entry") from None

    def scan_views(self, name: str) -> list[ScanView]:
        """The fused views of the latest scan of ``name`` (frame order); [] if the scan stored none."""
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            rows = conn.execute(
                "SELECT v.frame_index, v.T_object_camera FROM scan_views v WHERE v.scan_id = "
                "(SELECT max(id) FROM scans WHERE object_id = ?) ORDER BY v.frame_index", (object_id,)).fetchall()
        return [ScanView(frame_index=int(r[0]), T_object_camera=_transform_from_blob(r[1])) for r in rows]

    def model_alignment(self, name: str) -> ModelAlignment | None:
        """The latest scan's alignment to the generator's model frame (synthetic scans), else None."""
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            row = conn.execute("SELECT model_name, T_model_object FROM scans WHERE object_id = ? "
                               "AND T_model_object IS NOT NULL ORDER BY id DESC LIMIT 1", (object_id,)).fetchone()
        return None if row is None else ModelAlignment(row[0], _transform_from_blob(row[1]))

    def scans(self, name: str) -> list[ScanRecord]:
        """The scans of object ``name``, oldest first."""
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            rows = conn.execute(
                "SELECT id, dataset, config, metrics, provenance, created FROM scans WHERE object_id = ? ORDER BY id",
                (object_id,),
            ).fetchall()
        return [ScanRecord(id=r[0], name=name, dataset=r[1], config=self._json_field(r[2], name, "scan config"),
                           metrics=self._json_field(r[3], name, "scan metrics"),
                           provenance=self._json_field(r[4], name, "scan provenance"), created=r[5]) for r in rows]

    def feature_models(self, name: str, *, kind: str | None = None) -> list[FeatureModelRecord]:
        """The feature models of object ``name`` (optionally of one ``kind``), oldest first."""
        query = "SELECT id, kind, data, config, created, format_version FROM feature_models WHERE object_id = ?"
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            if kind is None:
                rows = conn.execute(query + " ORDER BY id", (object_id,)).fetchall()
            else:
                rows = conn.execute(query + " AND kind = ? ORDER BY id", (object_id, kind)).fetchall()
        return [FeatureModelRecord(id=r[0], name=name, kind=r[1], data=bytes(r[2]),
                                   config=self._json_field(r[3], name, "feature model config"), created=r[4],
                                   format_version=int(r[5])) for r in rows]

    def grasps(self, name: str, *, flavour: str | None = None) -> list[GraspRecord]:
        """The grasps of object ``name`` (optionally of one flavour), in the order they were stored."""
        if flavour is not None and flavour not in FLAVOURS:
            raise InvalidRecordError(f"grasp flavour {flavour!r} is not one of {', '.join(FLAVOURS)}")
        query = ("SELECT id, flavour, T_object_gripper, alpha_rad, energy, planner_config_id, mesh_sha256, outcome "
                 "FROM grasps WHERE object_id = ?")
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            if flavour is None:
                rows = conn.execute(query + " ORDER BY id", (object_id,)).fetchall()
            else:
                rows = conn.execute(query + " AND flavour = ? ORDER BY id", (object_id, flavour)).fetchall()
        return [GraspRecord(flavour=r[1], T_object_gripper=_transform_from_blob(r[2]), alpha_rad=r[3], energy=r[4],
                            id=r[0], planner_config_id=r[5], mesh_sha256=r[6],
                            outcome=self._json_field(r[7], name, f"outcome of grasp {r[0]}")) for r in rows]

    def grasp_counts(self, name: str) -> dict[str, int]:
        """Number of stored grasps of object ``name`` per flavour (every flavour present)."""
        with self._read() as conn:
            object_id = self._object_id(conn, name)
            rows = dict(conn.execute("SELECT flavour, count(*) FROM grasps WHERE object_id = ? GROUP BY flavour",
                                     (object_id,)).fetchall())
        return {f: int(rows.get(f, 0)) for f in FLAVOURS}

    def planner_configs(self, ids: Iterable[int] | None = None) -> dict[int, dict]:
        """Planner configs by id (all, or those in ``ids``)."""
        with self._read() as conn:
            rows = conn.execute("SELECT id, config FROM planner_configs ORDER BY id").fetchall()
        wanted = None if ids is None else set(ids)
        return {r[0]: self._json_field(r[1], f"planner config {r[0]}", "planner config")
                for r in rows if wanted is None or r[0] in wanted}
