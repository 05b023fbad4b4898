"""The persistent demo store: one SQLite database (WAL mode) under a data directory.

Layout (`<data_dir>/demos.sqlite3`, schema version `SCHEMA_VERSION`):

- `meta(key, value)`: `schema_version`, `format` ("lensdff-demo-store").
- `demos`: the index, one row per demo: demo_id, object_name, prompt, primitive, backend,
  feature_dim, num_points, created_s (Unix time), schema_version.
- `arrays`: one row per (demo_id, name): dtype (NumPy name), shape (JSON list of ints) and
  the raw little-endian bytes. Never pickles. `ARRAY_SPECS` lists every array.
- `validation`: at most one row per demo: how many of `grasps` simulated grasps planned
  with it on the validation objects held (`lensdff tune demos`), and when that was set.
  Deleted with its demo; not exported (it measures this robot's planner and evaluator).
  Stores made before the table existed get it, empty, when opened for writing.

Atomicity: `add` writes the index row and every array in one transaction (BEGIN
IMMEDIATE ... COMMIT), so a crash or SIGKILL during `add` leaves the store as it was; with
`synchronous=FULL` a committed demo survives power loss too. Many processes may open the
same store (distill instances on one host sharing its data directory): writers queue on
SQLite's lock (every write is BEGIN IMMEDIATE, waiting up to `busy_timeout_s`), readers
never wait for them (WAL), and a demo is read in one read transaction, so a demo another
process deletes meanwhile is read whole or not at all. WAL needs the processes on one
host: its shared-memory index does not work across a network file system, so a store
is never shared over NFS (docs/deployment.md, "One demo store for a lab").

Errors: malformed records, ids, import files, or a record of another vision-language
backend -> BadRequestError; an unknown id -> NotFoundError; a store that cannot be written
(read-only directory or file, disk full, `max_bytes` reached, lock timeout) ->
UnavailableError, and the store stays readable. A store in a read-only directory is opened
read-only (immutable) so list/get keep working.

Export files are SQLite databases with the same schema (journal mode DELETE, a single
self-contained file); `import_` validates every row and array before writing any.

Tuned thresholds: `<data_dir>/tau.json` (`TAU_FILE`), a JSON object of backend -> Eq. 2
tau (`lensdff tune tau` sets one through distill's `tau` verb), written like the export
files: a temporary file next to it, synced, renamed into place, under an exclusive lock
(flock) on the data directory, so writers in several processes take turns and none loses
another's backend. `TauTable` reads it for the service, again whenever the file changes.
"""

from __future__ import annotations

import builtins
import fcntl
import json
import logging
import math
import os
import re
import secrets
import sqlite3
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from lensdff.distill.views import Cloud
from lensdff.shared.deadline import check_deadline
from lensdff.shared.errors import BadRequestError, NotFoundError, UnavailableError
from lensdff.shared.messages import (
    MAX_VALIDATION_GRASPS,
    NUM_HAND_JOINTS,
    PRIMITIVES,
    DemoSummary,
)

logger = logging.getLogger(__name__)

# The 24-D grasp vector of shared/hand/grasp.py (joints, translation 3, rotation 6D 6). Its
# GRASP_DIM is not imported because lensdff.shared.hand imports torch (seconds of start-up
# for every store process); tests/distill/test_distill_store.py checks the two agree.
GRASP_DIM = NUM_HAND_JOINTS + 3 + 6
SCHEMA_VERSION = 1
STORE_FORMAT = "lensdff-demo-store"
DB_FILENAME = "demos.sqlite3"
MAX_OBJECT_NAME_CHARS = 128  # as messages.Demo
MAX_PROMPT_CHARS = 512
MAX_ID_CHARS = 128
# Letters, digits, '-' and '_' only: no '/', '.', NUL or spaces, so an id is always a safe
# file or key-expression segment.
DEMO_ID_PATTERN = re.compile(rf"[A-Za-z0-9][A-Za-z0-9_-]{{0,{MAX_ID_CHARS - 1}}}")


@dataclass(frozen=True)
class ArraySpec:
    """What one stored array must be: exact dtype, shape pattern ("N", "D", "V" are the
    record's point count, feature dimension and view count), required or optional."""

    dtype: str
    shape: tuple[int | str, ...]
    required: bool = True


ARRAY_SPECS: Mapping[str, ArraySpec] = {
    "points_world": ArraySpec("float32", ("N", 3)),  # fused object points, world, metres
    "normals_world": ArraySpec("float32", ("N", 3)),  # unit normals
    "colors_rgb": ArraySpec("uint8", ("N", 3)),
    "features": ArraySpec("float16", ("N", "D")),  # raw vision features (never aligned)
    "language_feature": ArraySpec("float32", ("D",)),  # the demo prompt's text feature
    "grasp": ArraySpec("float32", (GRASP_DIM,)),  # 24-D g of shared/hand/grasp.py
    "grasp_joints_pre": ArraySpec("float32", (NUM_HAND_JOINTS,)),  # radians
    "grasp_joints_target": ArraySpec("float32", (NUM_HAND_JOINTS,)),  # radians
    "grasp_feature": ArraySpec("float32", ("D",)),  # mean raw feature at the demo's hand points
    # Optional per-view data.
    "view_index": ArraySpec("int16", ("N",), required=False),  # view of each fused point
    "T_world_camera": ArraySpec("float64", ("V", 4, 4), required=False),  # each view's camera
}


@dataclass(frozen=True, kw_only=True)
class DemoRecord:
    """One demo as stored: index fields and arrays (shapes/dtypes in `ARRAY_SPECS`).

    For `add`, leave `demo_id` None to have one generated (`<object>-<primitive>-<8 hex>`)
    and `created_s` None for the current time; `get` returns both set.
    """

    object_name: str
    prompt: str
    primitive: str
    backend: str  # VisionLanguageBackend.name that made `features` and `language_feature`
    points_world: np.ndarray  # (N, 3) float32
    normals_world: np.ndarray  # (N, 3) float32
    colors_rgb: np.ndarray  # (N, 3) uint8
    features: np.ndarray  # (N, D) float16
    language_feature: np.ndarray  # (D,) float32
    grasp: np.ndarray  # (24,) float32
    grasp_joints_pre: np.ndarray  # (15,) float32
    grasp_joints_target: np.ndarray  # (15,) float32
    grasp_feature: np.ndarray  # (D,) float32
    view_index: np.ndarray | None = None  # (N,) int16
    T_world_camera: np.ndarray | None = None  # (V, 4, 4) float64
    demo_id: str | None = None
    created_s: float | None = None
    schema_version: int = SCHEMA_VERSION

    @classmethod
    def of_cloud(cls, cloud: Cloud, **fields: Any) -> DemoRecord:
        """A new record of a fused demo cloud (its points, normals, colours, features and
        view index) and the other `fields`, every array cast to its `ARRAY_SPECS` dtype."""
        values = {
            "points_world": cloud.points_world,
            "normals_world": cloud.normals_world,
            "colors_rgb": cloud.colors_rgb,
            "features": cloud.features,
            "view_index": cloud.view_index,
            **fields,
        }
        for name, spec in ARRAY_SPECS.items():
            if values.get(name) is not None:
                values[name] = np.asarray(values[name]).astype(spec.dtype)
        return cls(**values)

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])

    @property
    def num_points(self) -> int:
        return int(self.points_world.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """The record's arrays by `ARRAY_SPECS` name (optional ones only when set)."""
        out = {}
        for name in ARRAY_SPECS:
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    def cloud(self) -> Cloud:
        """The fused demo cloud for `domain.align` (features stay float16)."""
        return Cloud(
            points_world=self.points_world,
            normals_world=self.normals_world,
            colors_rgb=self.colors_rgb,
            features=self.features,
            view_index=self.view_index,
        )

    def summary(self) -> DemoSummary:
        if self.demo_id is None or self.created_s is None:
            raise BadRequestError("a record without demo_id/created_s has no summary yet")
        return DemoSummary(
            demo_id=self.demo_id,
            object_name=self.object_name,
            prompt=self.prompt,
            primitive=self.primitive,  # type: ignore[arg-type]
            backend=self.backend,
            feature_dim=self.feature_dim,
            num_points=self.num_points,
            created_s=self.created_s,
        )


def validate_demo_id(demo_id: object) -> str:
    """The id if it matches `DEMO_ID_PATTERN`, else BadRequestError (no path tricks)."""
    if not isinstance(demo_id, str) or DEMO_ID_PATTERN.fullmatch(demo_id) is None:
        raise BadRequestError(
            f"invalid demo id {demo_id!r}: 1-{MAX_ID_CHARS} characters of letters, digits, "
            "'-' and '_', starting with a letter or digit"
        )
    return demo_id


def new_demo_id(object_name: str, primitive: str) -> str:
    """`<object slug>-<primitive>-<8 hex>`, e.g. "white-mug-cylindrical-1f3a9c0b"."""
    slug = re.sub(r"[^a-z0-9]+", "-", object_name.lower()).strip("-")[:48].strip("-")
    return f"{slug or 'demo'}-{primitive}-{secrets.token_hex(4)}"


# ---- validation -------------------------------------------------------------------------
def _check_text(value: object, name: str, max_chars: int) -> str:
    if not isinstance(value, str) or not value.strip():
        raise BadRequestError(f"{name} must be a non-empty string, got {value!r}")
    if len(value) > max_chars or "\x00" in value:
        raise BadRequestError(f"{name} must be at most {max_chars} characters and have no NUL")
    return value


def validate_record(
    record: DemoRecord, backend: str | None = None, feature_dim: int | None = None
) -> None:
    """Every index field and array of `record` (BadRequestError naming what is wrong).

    backend, feature_dim: what the running service uses; a record of another backend or
    dimension is refused, because feature spaces of different backends do not compare.
    """
    if record.demo_id is not None:
        validate_demo_id(record.demo_id)
    _check_text(record.object_name, "object_name", MAX_OBJECT_NAME_CHARS)
    _check_text(record.prompt, "prompt", MAX_PROMPT_CHARS)
    _check_text(record.backend, "backend", MAX_OBJECT_NAME_CHARS)
    if record.primitive not in PRIMITIVES:
        raise BadRequestError(f"unknown primitive {record.primitive!r}; expected {PRIMITIVES}")
    if record.schema_version != SCHEMA_VERSION:
        raise BadRequestError(
            f"demo schema version {record.schema_version}, this store reads {SCHEMA_VERSION}"
        )
    if record.created_s is not None and not (
        isinstance(record.created_s, float | int) and math.isfinite(record.created_s)
    ):
        raise BadRequestError(f"created_s must be a finite time, got {record.created_s!r}")
    sizes: dict[str, int] = {}
    for name, spec in ARRAY_SPECS.items():
        value = getattr(record, name)
        if value is None:
            if spec.required:
                raise BadRequestError(f"demo array {name} is missing")
            continue
        _check_array(name, value, spec, sizes)
    if sizes["N"] == 0 or sizes["D"] == 0:
        raise BadRequestError(f"demo has {sizes['N']} points of dimension {sizes['D']}")
    if backend is not None and record.backend != backend:
        raise BadRequestError(
            f"demo was recorded with vision-language backend {record.backend!r} but this "
            f"service runs {backend!r}: their feature spaces differ; record the demo again "
            "with this backend"
        )
    if feature_dim is not None and sizes["D"] != feature_dim:
        raise BadRequestError(
            f"demo features have dimension {sizes['D']} but backend {backend!r} gives {feature_dim}"
        )


def _check_array(name: str, value: object, spec: ArraySpec, sizes: dict[str, int]) -> None:
    if not isinstance(value, np.ndarray):
        raise BadRequestError(f"demo array {name} must be a NumPy array, got {type(value)}")
    if value.dtype != np.dtype(spec.dtype):
        raise BadRequestError(f"demo array {name} must be {spec.dtype}, got {value.dtype}")
    if value.ndim != len(spec.shape):
        raise BadRequestError(f"demo array {name} must have shape {spec.shape}, got {value.shape}")
    for axis, (want, got) in enumerate(zip(spec.shape, value.shape, strict=True)):
        if isinstance(want, int):
            if got != want:
                raise BadRequestError(
                    f"demo array {name} must have shape {spec.shape}, got {value.shape}"
                )
        elif sizes.setdefault(want, got) != got:
            raise BadRequestError(
                f"demo array {name} has {got} along axis {axis} ({want}) but other arrays "
                f"have {sizes[want]}"
            )
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        raise BadRequestError(f"demo array {name} has NaN or inf entries")


def _encode(value: np.ndarray) -> tuple[str, str, bytes]:
    little = value.astype(value.dtype.newbyteorder("<"), copy=False)
    return value.dtype.name, json.dumps(list(value.shape)), np.ascontiguousarray(little).tobytes()


def _decode(name: str, dtype: str, shape_json: str, data: bytes) -> np.ndarray:
    """Bytes from the database -> array; BadRequestError if they do not fit `ARRAY_SPECS`."""
    spec = ARRAY_SPECS.get(name)
    if spec is None:
        raise BadRequestError(f"unknown demo array {name!r}")
    if dtype != spec.dtype:
        raise BadRequestError(f"demo array {name} is stored as {dtype!r}, expected {spec.dtype}")
    try:
        shape = json.loads(shape_json)
    except (TypeError, ValueError):
        raise BadRequestError(f"demo array {name} has a malformed shape {shape_json!r}") from None
    if (
        not isinstance(shape, list)
        or len(shape) != len(spec.shape)
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)
    ):
        raise BadRequestError(f"demo array {name} has an invalid shape {shape_json!r}")
    item = np.dtype(dtype).newbyteorder("<")
    if not isinstance(data, bytes) or len(data) != math.prod(shape) * item.itemsize:
        size = len(data) if isinstance(data, bytes) else type(data).__name__
        raise BadRequestError(f"demo array {name}: {size} bytes do not fit shape {shape}")
    return np.frombuffer(data, dtype=item).astype(np.dtype(dtype)).reshape(shape)


# ---- the store --------------------------------------------------------------------------
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS demos (
    demo_id TEXT PRIMARY KEY,
    object_name TEXT NOT NULL,
    prompt TEXT NOT NULL,
    primitive TEXT NOT NULL,
    backend TEXT NOT NULL,
    feature_dim INTEGER NOT NULL,
    num_points INTEGER NOT NULL,
    created_s REAL NOT NULL,
    schema_version INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS demos_by_primitive ON demos (primitive, object_name);
CREATE TABLE IF NOT EXISTS arrays (
    demo_id TEXT NOT NULL REFERENCES demos (demo_id) ON DELETE CASCADE,
    name TEXT NOT NULL,
    dtype TEXT NOT NULL,
    shape TEXT NOT NULL,
    data BLOB NOT NULL,
    PRIMARY KEY (demo_id, name)
);
CREATE TABLE IF NOT EXISTS validation (
    demo_id TEXT PRIMARY KEY REFERENCES demos (demo_id) ON DELETE CASCADE,
    held INTEGER NOT NULL,
    grasps INTEGER NOT NULL,
    updated_s REAL NOT NULL
);
"""
_INDEX_COLUMNS = (
    "demo_id",
    "object_name",
    "prompt",
    "primitive",
    "backend",
    "feature_dim",
    "num_points",
    "created_s",
    "schema_version",
)
_INDEX_FIELDS = ("demo_id", "object_name", "prompt", "primitive", "backend", "created_s")


class DemoStore:
    """Demos on disk: add, list, get, delete, export, import (see module docstring).

    data_dir: created if missing. backend, feature_dim: the running service's
    vision-language backend; when given, `add` and `import_` refuse other backends
    (list/get still show every demo). max_bytes: optional cap on the database size (adds
    beyond it fail with UnavailableError, like a full disk). create: False to refuse
    (NotFoundError) a directory that holds no store yet instead of starting one. Safe to
    share between threads; many processes may open the same directory.
    """

    def __init__(
        self,
        data_dir: Path | str,
        backend: str | None = None,
        feature_dim: int | None = None,
        *,
        busy_timeout_s: float = 30.0,
        max_bytes: int | None = None,
        create: bool = True,
        _in_transaction: Callable[[str], None] | None = None,
    ) -> None:
        # `_in_transaction(demo_id)` runs inside `add`'s transaction, after every row is
        # written and before COMMIT: the crash-safety test kills the process there.
        self.data_dir = Path(data_dir)
        self.path = self.data_dir / DB_FILENAME
        self.backend = backend
        self.feature_dim = feature_dim
        self.read_only = False
        self._lock = threading.Lock()
        self._in_transaction = _in_transaction
        self._busy_timeout_s = busy_timeout_s
        if not create and not self.path.is_file():
            raise NotFoundError(
                f"no demo store in {self.data_dir} (no {DB_FILENAME}): the distill service "
                "keeps it in its data_dir, LENSDFF_HOME/data by default"
            )
        self._conn = self._open()
        if max_bytes is not None:
            page_size = self._conn.execute("PRAGMA page_size").fetchone()[0]
            self._conn.execute(f"PRAGMA max_page_count = {max(1, int(max_bytes) // page_size)}")

    # ---- opening --------------------------------------------------------------------
    def _open(self) -> sqlite3.Connection:
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise UnavailableError(
                f"cannot create demo store directory {self.data_dir}: {error}"
            ) from None
        try:
            conn = self._connect(_uri(self.path))
            conn.execute("PRAGMA journal_mode = WAL")
            conn.execute("PRAGMA synchronous = FULL")
            with conn:
                conn.execute("BEGIN IMMEDIATE")
                for statement in filter(None, (s.strip() for s in _SCHEMA.split(";"))):
                    conn.execute(statement)
                self._init_meta(conn)
            return conn
        except sqlite3.OperationalError as error:
            not_writable = "readonly" in str(error) or "unable to open" in str(error)
            if not (self.path.exists() and not_writable):
                raise UnavailableError(f"cannot open demo store {self.path}: {error}") from None
            logger.warning("demo store %s is not writable (%s): opened read-only", self.path, error)
        self.read_only = True
        conn = sqlite3.connect(
            _uri(self.path, "?mode=ro"),
            uri=True,
            timeout=self._busy_timeout_s,
            isolation_level=None,
            check_same_thread=False,
        )
        try:
            # Works where WAL's -shm/-wal files exist (e.g. left by a crash): sees the WAL.
            self._configure(conn)
            conn.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        except sqlite3.OperationalError:
            conn.close()
        else:
            self._check_meta(conn)
            return conn
        # A read-only directory cannot get a new -shm file: read the file as immutable
        # (nothing can write it there, and without -wal everything is in the main file).
        conn = self._connect(_uri(self.path, "?mode=ro&immutable=1"))
        self._check_meta(conn)
        return conn

    def _connect(self, uri: str) -> sqlite3.Connection:
        conn = sqlite3.connect(
            uri,
            uri=True,
            timeout=self._busy_timeout_s,
            isolation_level=None,  # explicit BEGIN/COMMIT only
            check_same_thread=False,  # guarded by self._lock
        )
        self._configure(conn)
        return conn

    @staticmethod
    def _configure(conn: sqlite3.Connection) -> None:
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA trusted_schema = OFF")

    @staticmethod
    def _init_meta(conn: sqlite3.Connection) -> None:
        rows = dict(conn.execute("SELECT key, value FROM meta").fetchall())
        if not rows:
            conn.executemany(
                "INSERT INTO meta (key, value) VALUES (?, ?)",
                [("schema_version", str(SCHEMA_VERSION)), ("format", STORE_FORMAT)],
            )
            return
        DemoStore._check_meta_rows(rows, "demo store")
        # A real write: SQLite silently opens a file it cannot write read-only, and this
        # is how `_open` finds out (the transaction it is in changes nothing else).
        conn.execute("UPDATE meta SET value = value WHERE key = 'format'")

    @staticmethod
    def _check_meta(conn: sqlite3.Connection, what: str = "demo store") -> None:
        try:
            rows = dict(conn.execute("SELECT key, value FROM meta").fetchall())
        except sqlite3.DatabaseError as error:
            raise BadRequestError(f"{what} is not a LensDFF demo database: {error}") from None
        DemoStore._check_meta_rows(rows, what)

    @staticmethod
    def _check_meta_rows(rows: dict[str, str], what: str) -> None:
        if rows.get("format") != STORE_FORMAT:
            raise BadRequestError(f"{what} is not a LensDFF demo database (format {rows!r})")
        if rows.get("schema_version") != str(SCHEMA_VERSION):
            raise BadRequestError(
                f"{what} has schema version {rows.get('schema_version')!r}; this code reads "
                f"{SCHEMA_VERSION}"
            )

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> DemoStore:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # ---- writing --------------------------------------------------------------------
    def _writable(self) -> None:
        if self.read_only:
            raise UnavailableError(f"demo store {self.path} is read-only; it cannot take demos")

    def add(self, record: DemoRecord) -> DemoSummary:
        """Validate and store `record` atomically; returns its summary (id, created time).

        BadRequestError: invalid record, other backend, or `record.demo_id` already taken.
        UnavailableError: the store cannot be written (nothing is written then).
        """
        validate_record(record, self.backend, self.feature_dim)
        self._writable()
        demo_id = record.demo_id or new_demo_id(record.object_name, record.primitive)
        created_s = float(record.created_s) if record.created_s is not None else time.time()
        stored = replace(record, demo_id=demo_id, created_s=created_s)
        (written,) = self._write([stored], generated_id=record.demo_id is None)
        logger.info("added demo %s (%d points)", written.demo_id, written.num_points)
        return written.summary()

    def _write(
        self, records: builtins.list[DemoRecord], generated_id: bool = False
    ) -> builtins.list[DemoRecord]:
        """Insert `records` in one transaction, all or none; returns them as written.

        Serving a request whose deadline has passed (its caller was told `timeout` and
        may send the demo again), nothing is written: `RequestTimeoutError`."""
        with self._lock:
            check_deadline("before writing to the demo store (nothing was written)")
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                try:
                    written = []
                    for record in records:
                        if generated_id and self._exists(str(record.demo_id)):
                            # 32 random bits collided (odds ~1e-9 per demo): draw again.
                            new_id = new_demo_id(record.object_name, record.primitive)
                            record = replace(record, demo_id=new_id)
                        _insert_record(self._conn, record)
                        written.append(record)
                    if self._in_transaction is not None:
                        self._in_transaction(str(records[0].demo_id))
                    self._conn.execute("COMMIT")
                except BaseException:
                    self._conn.execute("ROLLBACK")
                    raise
            except sqlite3.IntegrityError:
                taken = [r.demo_id for r in records if self._exists(str(r.demo_id))]
                raise BadRequestError(f"demo id(s) already in the store: {taken}") from None
            except sqlite3.OperationalError as error:
                raise UnavailableError(
                    f"cannot write demo store {self.path}: {error} (read-only or full "
                    "disk?); nothing was written"
                ) from None
        return written

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction under the lock (BEGIN IMMEDIATE ... COMMIT, ROLLBACK on
        any error); a store that cannot be written raises UnavailableError."""
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
                try:
                    yield self._conn
                    self._conn.execute("COMMIT")
                except BaseException:
                    self._conn.execute("ROLLBACK")
                    raise
            except sqlite3.OperationalError as error:
                raise UnavailableError(f"cannot write demo store {self.path}: {error}") from None

    @contextmanager
    def _snapshot(self) -> Iterator[None]:
        """One read transaction (held `_lock`): the statements inside see one state of
        the store, whatever other processes commit meanwhile."""
        self._conn.execute("BEGIN")
        try:
            yield
        finally:
            self._conn.execute("COMMIT")

    def _exists(self, demo_id: str) -> bool:
        row = self._conn.execute("SELECT 1 FROM demos WHERE demo_id = ?", (demo_id,)).fetchone()
        return row is not None

    def delete(self, demo_id: str) -> None:
        """Remove a demo and its arrays; NotFoundError if there is none with that id."""
        validate_demo_id(demo_id)
        self._writable()
        with self._transaction() as conn:
            cursor = conn.execute("DELETE FROM demos WHERE demo_id = ?", (demo_id,))
        if cursor.rowcount == 0:
            raise NotFoundError(f"no demo {demo_id!r} in the store")
        logger.info("deleted demo %s", demo_id)

    def set_validation(self, demo_id: str, held: int, grasps: int) -> DemoSummary:
        """Record that `held` of `grasps` validation grasps with this demo held (replacing
        any earlier tally); the demo's summary with it. NotFoundError for an unknown id."""
        validate_demo_id(demo_id)
        for name, value in (("held", held), ("grasps", grasps)):
            if not isinstance(value, int) or isinstance(value, bool):
                raise BadRequestError(f"validation {name} must be an integer, got {value!r}")
        if not 1 <= grasps <= MAX_VALIDATION_GRASPS or not 0 <= held <= grasps:
            raise BadRequestError(
                f"validation of {demo_id!r}: need 0 <= held <= grasps and 1 <= grasps <= "
                f"{MAX_VALIDATION_GRASPS}, got held={held} grasps={grasps}"
            )
        self._writable()
        with self._transaction() as conn:
            if not self._exists(demo_id):
                raise NotFoundError(f"no demo {demo_id!r} in the store")
            conn.execute(
                "INSERT OR REPLACE INTO validation (demo_id, held, grasps, updated_s) "
                "VALUES (?, ?, ?, ?)",
                (demo_id, held, grasps, time.time()),
            )
        logger.info("validation of demo %s: %d of %d held", demo_id, held, grasps)
        (summary,) = self._summaries(["demo_id = ?"], [demo_id])
        return summary

    def validation(self) -> dict[str, tuple[int, int]]:
        """demo_id -> (held, grasps) of every validated demo."""
        with self._lock:
            if not self._has_validation_table(self._conn):
                return {}
            rows = self._conn.execute("SELECT demo_id, held, grasps FROM validation").fetchall()
        return {demo_id: (held, grasps) for demo_id, held, grasps in rows}

    @staticmethod
    def _has_validation_table(conn: sqlite3.Connection) -> bool:
        # A store opened read-only that predates the table does not have it.
        query = "SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'validation'"
        return conn.execute(query).fetchone() is not None

    # ---- reading --------------------------------------------------------------------
    def list(
        self, primitive: str | None = None, object_name: str | None = None
    ) -> builtins.list[DemoSummary]:
        """Summaries of the demos, oldest first, optionally of one primitive / object."""
        if primitive is not None and primitive not in PRIMITIVES:
            raise BadRequestError(f"unknown primitive {primitive!r}; expected {PRIMITIVES}")
        clauses, params = [], []
        if primitive is not None:
            clauses.append("primitive = ?")
            params.append(primitive)
        if object_name is not None:
            clauses.append("object_name = ?")
            params.append(object_name)
        return self._summaries(clauses, params)

    def _summaries(
        self, clauses: builtins.list[str], params: builtins.list[str]
    ) -> builtins.list[DemoSummary]:
        """Summaries (with their validation tallies) of the demos matching every clause."""
        with self._lock:
            tally = "v.held, v.grasps" if self._has_validation_table(self._conn) else "NULL, NULL"
            query = f"SELECT {', '.join('d.' + c for c in _INDEX_COLUMNS)}, {tally} FROM demos d"
            if tally != "NULL, NULL":
                query += " LEFT JOIN validation v ON v.demo_id = d.demo_id"
            if clauses:
                query += " WHERE " + " AND ".join(f"d.{c}" for c in clauses)
            rows = self._conn.execute(query + " ORDER BY d.created_s, d.demo_id", params).fetchall()
        return [
            DemoSummary(
                demo_id=row[0],
                object_name=row[1],
                prompt=row[2],
                primitive=row[3],
                backend=row[4],
                feature_dim=row[5],
                num_points=row[6],
                created_s=row[7],
                validation_held=row[9],
                validation_grasps=row[10],
            )
            for row in rows
        ]

    def get(self, demo_id: str, *, check_backend: bool = False) -> DemoRecord:
        """The full record; NotFoundError if absent.

        check_backend: refuse (BadRequestError) a demo of another backend than the store's,
        as the service must before aligning it with the current backend's features.
        """
        validate_demo_id(demo_id)
        with self._lock, self._snapshot():
            records = self._read(self._conn, [demo_id])
        if not records:
            raise NotFoundError(f"no demo {demo_id!r} in the store")
        (record,) = records
        if check_backend:
            self._check_backend(record.backend, record.feature_dim, demo_id)
        return record

    def check_backend(self, backend: str, what: str) -> None:
        """BadRequestError unless this store takes `backend`'s demos (any, without a
        backend of its own); `what` names what `backend` made, for the message."""
        if self.backend is not None and backend != self.backend:
            raise BadRequestError(
                f"{what} were made by vision-language backend {backend!r} but this distill "
                f"service works with {self.backend!r}: their feature spaces differ"
            )

    def _check_backend(self, backend: str, feature_dim: int, demo_id: str) -> None:
        if self.backend is not None and backend != self.backend:
            raise BadRequestError(
                f"demo {demo_id!r} was recorded with vision-language backend {backend!r} but "
                f"this service runs {self.backend!r}: their feature spaces differ"
            )
        if self.feature_dim is not None and feature_dim != self.feature_dim:
            raise BadRequestError(
                f"demo {demo_id!r} has feature dimension {feature_dim}, the backend gives "
                f"{self.feature_dim}"
            )

    def candidates(self, primitive: str) -> builtins.list[tuple[str, np.ndarray]]:
        """(demo_id, grasp_feature (D,) float32) of the primitive's demos that this store's
        backend can use, oldest first: the input of `domain.retrieve` (no clouds loaded)."""
        if primitive not in PRIMITIVES:
            raise BadRequestError(f"unknown primitive {primitive!r}; expected {PRIMITIVES}")
        query = (
            "SELECT d.demo_id, d.backend, d.feature_dim, a.dtype, a.shape, a.data FROM demos d "
            "JOIN arrays a ON a.demo_id = d.demo_id AND a.name = 'grasp_feature' "
            "WHERE d.primitive = ? ORDER BY d.created_s, d.demo_id"
        )
        with self._lock:
            rows = self._conn.execute(query, (primitive,)).fetchall()
        out = []
        for demo_id, backend, feature_dim, dtype, shape, data in rows:
            if (self.backend is not None and backend != self.backend) or (
                self.feature_dim is not None and feature_dim != self.feature_dim
            ):
                continue
            out.append((demo_id, _decode("grasp_feature", dtype, shape, data)))
        return out

    def _read(
        self, conn: sqlite3.Connection, demo_ids: Iterable[str], what: str = "demo store"
    ) -> builtins.list[DemoRecord]:
        """Records for `demo_ids` that exist (validated as `add` would, BadRequestError)."""
        records = []
        for demo_id in demo_ids:
            index = conn.execute(
                f"SELECT {', '.join(_INDEX_COLUMNS)} FROM demos WHERE demo_id = ?", (demo_id,)
            ).fetchone()
            if index is None:
                continue
            row = dict(zip(_INDEX_COLUMNS, index, strict=True))
            arrays: dict[str, np.ndarray] = {}
            for name, dtype, shape, data in conn.execute(
                "SELECT name, dtype, shape, data FROM arrays WHERE demo_id = ?", (demo_id,)
            ):
                arrays[name] = _decode(name, dtype, shape, data)
            try:
                record = DemoRecord(
                    **{key: row[key] for key in _INDEX_FIELDS},
                    schema_version=row["schema_version"],
                    **{name: arrays.get(name) for name in ARRAY_SPECS},  # type: ignore[arg-type]
                )
            except TypeError as error:
                raise BadRequestError(f"{what}: demo {demo_id!r} is malformed: {error}") from None
            try:
                validate_record(record)
            except BadRequestError as error:
                raise BadRequestError(f"{what}: demo {demo_id!r}: {error.message}") from None
            if row["feature_dim"] != record.feature_dim or row["num_points"] != record.num_points:
                raise BadRequestError(
                    f"{what}: demo {demo_id!r} index says {row['num_points']} points of "
                    f"dimension {row['feature_dim']}, its arrays {record.num_points} x "
                    f"{record.feature_dim}"
                )
            records.append(record)
        return records

    # ---- export / import ------------------------------------------------------------
    def export(self, path: Path | str, ids: Iterable[str] | None = None) -> builtins.list[str]:
        """Write demos (all, or `ids`) to one SQLite file at `path`; returns the ids.

        The file is written next to `path` under a temporary name and renamed into place,
        so `path` is either the old file or the complete new one.
        """
        path = Path(path)
        with self._lock, self._snapshot():
            if ids is None:
                wanted = [r[0] for r in self._conn.execute("SELECT demo_id FROM demos")]
            else:
                wanted = [validate_demo_id(demo_id) for demo_id in ids]
                missing = [demo_id for demo_id in wanted if not self._exists(demo_id)]
                if missing:
                    raise NotFoundError(f"cannot export demos not in the store: {missing}")
            records = self._read(self._conn, wanted)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            handle, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
            os.close(handle)
        except OSError as error:
            raise UnavailableError(f"cannot write export file {path}: {error}") from None
        try:
            out = sqlite3.connect(temp_name, isolation_level=None)
            try:
                out.execute("PRAGMA journal_mode = DELETE")
                out.execute("BEGIN")
                for statement in filter(None, (s.strip() for s in _SCHEMA.split(";"))):
                    out.execute(statement)
                self._init_meta(out)
                for record in records:
                    _insert_record(out, record)
                out.execute("COMMIT")
            finally:
                out.close()
            with open(temp_name, "rb") as written:
                os.fsync(written.fileno())
            os.replace(temp_name, path)
        except (OSError, sqlite3.Error) as error:
            Path(temp_name).unlink(missing_ok=True)
            raise UnavailableError(f"cannot write export file {path}: {error}") from None
        logger.info("exported %d demos to %s", len(records), path)
        return [str(r.demo_id) for r in records]

    def import_(self, path: Path | str) -> builtins.list[str]:
        """Add every demo of an export file; returns their ids.

        Everything is checked first (file format, schema version, ids, dtypes, shapes,
        dimensions, finiteness, backend, ids not already here); one bad demo refuses the
        whole file with BadRequestError and nothing is written.
        """
        path = Path(path)
        if not path.is_file():
            raise NotFoundError(f"no import file {path}")
        what = f"import file {path.name}"
        try:
            source = sqlite3.connect(_uri(path, "?mode=ro&immutable=1"), uri=True)
        except sqlite3.Error as error:
            raise BadRequestError(f"{what} cannot be opened: {error}") from None
        try:
            source.execute("PRAGMA trusted_schema = OFF")
            self._check_meta(source, what)
            kinds = dict(
                source.execute("SELECT name, type FROM sqlite_master WHERE type = 'table'")
            )
            if kinds.get("demos") != "table" or kinds.get("arrays") != "table":
                raise BadRequestError(f"{what} has no demos/arrays tables")
            ids = [row[0] for row in source.execute("SELECT demo_id FROM demos")]
            for demo_id in ids:
                validate_demo_id(demo_id)
            if len(set(ids)) != len(ids):
                raise BadRequestError(f"{what} has duplicate demo ids")
            orphans = source.execute(
                "SELECT COUNT(*) FROM arrays WHERE demo_id NOT IN (SELECT demo_id FROM demos)"
            ).fetchone()[0]
            if orphans:
                raise BadRequestError(f"{what} has {orphans} arrays of no demo")
            records = self._read(source, ids, what)
        except sqlite3.DatabaseError as error:
            raise BadRequestError(f"{what} is not a readable demo database: {error}") from None
        finally:
            source.close()
        for record in records:
            try:
                validate_record(record, self.backend, self.feature_dim)
            except BadRequestError as error:
                raise BadRequestError(f"{what}: demo {record.demo_id!r}: {error.message}") from None
        self._writable()
        with self._lock:
            taken = [str(r.demo_id) for r in records if self._exists(str(r.demo_id))]
        if taken:
            raise BadRequestError(f"{what}: demo ids already in the store: {taken}")
        if records:
            self._write(records)
        logger.info("imported %d demos from %s", len(records), path)
        return [str(r.demo_id) for r in records]


def _uri(path: Path, query: str = "") -> str:
    """A SQLite URI for `path` (percent-encoded, so '?' or '#' in a name are safe)."""
    return path.absolute().as_uri() + query


def _insert_record(conn: sqlite3.Connection, record: DemoRecord) -> None:
    """The index row and every array of `record`, inside the caller's transaction."""
    conn.execute(
        f"INSERT INTO demos ({', '.join(_INDEX_COLUMNS)}) VALUES "
        f"({', '.join('?' * len(_INDEX_COLUMNS))})",
        (
            record.demo_id,
            record.object_name,
            record.prompt,
            record.primitive,
            record.backend,
            record.feature_dim,
            record.num_points,
            record.created_s,
            record.schema_version,
        ),
    )
    conn.executemany(
        "INSERT INTO arrays (demo_id, name, dtype, shape, data) VALUES (?, ?, ?, ?, ?)",
        [(record.demo_id, name, *_encode(value)) for name, value in record.arrays().items()],
    )


# Every DemoRecord field is either an index field or an array (keeps the two in step).
assert {f.name for f in fields(DemoRecord)} == set(_INDEX_FIELDS) | set(ARRAY_SPECS) | {
    "schema_version"
}


# ---- tuned thresholds (tau.json) ----------------------------------------------------------
TAU_FILE = "tau.json"  # {backend name: tau}, written by `lensdff tune tau`


def read_tau_file(path: Path) -> dict[str, float]:
    """Tuned thresholds; a missing file is empty, a malformed one an error naming it."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        tuned = {str(k): float(v) for k, v in data.items()}
    except (ValueError, TypeError, AttributeError) as error:
        raise BadRequestError(f"{path}: not a JSON object of backend -> tau ({error})") from None
    for backend, tau in tuned.items():
        if not -1.0 <= tau <= 1.0:
            raise BadRequestError(f"{path}: tau for {backend!r} is {tau}, outside [-1, 1]")
    return tuned


@contextmanager
def _directory_lock(directory: Path) -> Iterator[None]:
    """An exclusive flock on `directory` itself (no lock file beside the data): writers
    of a file in it, in any process on this host, take turns. Closing releases it."""
    handle = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield
    finally:
        os.close(handle)


def write_tau_file(path: Path, backend: str, tau: float) -> None:
    """Set one backend's tau, atomically: `path` is either the old file or the new one.

    Read, changed and replaced under `_directory_lock`, so two processes setting tau at
    once (distill instances sharing a data directory) both keep their backend's value."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with _directory_lock(path.parent):
        _replace_tau_file(path, backend, tau)


def _replace_tau_file(path: Path, backend: str, tau: float) -> None:
    tuned = read_tau_file(path)
    tuned[backend] = float(tau)
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        os.fchmod(handle, 0o644)  # as a plain write would leave it, not mkstemp's 0600
        with os.fdopen(handle, "w") as temporary:
            temporary.write(json.dumps(tuned, indent=2, sort_keys=True))
            temporary.flush()
            os.fsync(temporary.fileno())
        os.replace(temp_name, path)
    except BaseException:
        Path(temp_name).unlink(missing_ok=True)
        raise


def tau_key(backend: str) -> str:
    """The tau table's key of a backend: CLIP backends (`clip:<weights>`) share the paper's
    CLIP tau; the embedded one (`embedded-minilm-v1@<weights digest>`) its family's."""
    if backend.startswith("clip:"):
        return "clip"
    return backend.split("@", 1)[0]


class TauTable:
    """The tuned thresholds of `<data_dir>/tau.json` for a running service: cached, and
    read again whenever the file's modification time changes; one writer at a time."""

    def __init__(self, data_dir: Path | str) -> None:
        self.path = Path(data_dir) / TAU_FILE
        self._cache: tuple[tuple[int, ...], dict[str, float]] | None = None
        self._lock = threading.Lock()  # one writer of tau.json at a time

    def read(self) -> dict[str, float]:
        """The file as it is now (backend key -> tau)."""
        return read_tau_file(self.path)

    def tau(self, backend: str, default: Callable[[str], float]) -> float:
        """The Eq. 2 threshold of `backend`: the tuned one (its own name first, then its
        `tau_key`), else `default(tau_key(backend))` (`DistillConfig.tau_for`)."""
        tuned = self.lookup(backend)
        return tuned if tuned is not None else default(tau_key(backend))

    def lookup(self, backend: str) -> float | None:
        """The tuned tau of `backend` (its own name first, then its `tau_key`), else None."""
        # The file's identity and times: a write by another process replaces the file
        # (a new inode), within the same clock tick too.
        try:
            stat = self.path.stat()
            version: tuple[int, ...] = (
                stat.st_ino,
                stat.st_size,
                stat.st_mtime_ns,
                stat.st_ctime_ns,
            )
        except FileNotFoundError:
            version = ()
        if self._cache is None or self._cache[0] != version:
            self._cache = (version, read_tau_file(self.path))
        tuned = self._cache[1]
        for key in (backend, tau_key(backend)):
            if key in tuned:
                return tuned[key]
        return None

    def set(self, key: str, tau: float) -> None:
        """Store `tau` for the table key `key` (see `tau_key`), atomically."""
        with self._lock:
            write_tau_file(self.path, key, tau)
