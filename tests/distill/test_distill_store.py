"""The demo store: exact round trips, filters, export/import, ids, backends, crash safety."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import shutil
import signal
import sqlite3
import time
from pathlib import Path

import numpy as np
import pytest
from lensdff.distill.store import (
    ARRAY_SPECS,
    DB_FILENAME,
    DEMO_ID_PATTERN,
    GRASP_DIM,
    DemoRecord,
    DemoStore,
    validate_demo_id,
)
from lensdff.shared.errors import BadRequestError, NotFoundError, UnavailableError

MINILM = "embedded-minilm-v1"
SPAWN = multiprocessing.get_context("spawn")


def make_record(
    seed: int = 0,
    num_points: int = 50,
    dim: int = 8,
    object_name: str = "white mug",
    primitive: str = "cylindrical",
    backend: str = MINILM,
    **overrides,
) -> DemoRecord:
    rng = np.random.default_rng(seed)
    fields = dict(
        object_name=object_name,
        prompt=f"a {object_name}",
        primitive=primitive,
        backend=backend,
        points_world=rng.normal(size=(num_points, 3)).astype(np.float32),
        normals_world=rng.normal(size=(num_points, 3)).astype(np.float32),
        colors_rgb=rng.integers(0, 256, (num_points, 3), dtype=np.uint8),
        features=rng.normal(size=(num_points, dim)).astype(np.float16),
        language_feature=rng.normal(size=dim).astype(np.float32),
        grasp=rng.normal(size=24).astype(np.float32),
        grasp_joints_pre=rng.uniform(0, 1, 15).astype(np.float32),
        grasp_joints_target=rng.uniform(0, 1, 15).astype(np.float32),
        grasp_feature=rng.normal(size=dim).astype(np.float32),
    )
    fields.update(overrides)
    return DemoRecord(**fields)


def assert_same(stored: DemoRecord, original: DemoRecord) -> None:
    for name in ("object_name", "prompt", "primitive", "backend", "schema_version"):
        assert getattr(stored, name) == getattr(original, name), name
    for name in ARRAY_SPECS:
        want, got = getattr(original, name), getattr(stored, name)
        if want is None:
            assert got is None, name
        else:
            assert got.dtype == want.dtype and got.shape == want.shape, name
            np.testing.assert_array_equal(got, want, err_msg=name)


def test_grasp_vector_size_is_the_hand_models():
    from lensdff.shared.hand import grasp  # imports torch: only here, not in the children

    assert GRASP_DIM == grasp.GRASP_DIM


# ---- round trip, list, delete -----------------------------------------------------------
def test_every_field_round_trips_exactly_and_survives_reopening(tmp_path):
    original = make_record(
        view_index=np.arange(50, dtype=np.int16) % 4,
        T_world_camera=np.tile(np.eye(4), (4, 1, 1)) + np.arange(4)[:, None, None] * 1e-9,
        created_s=1234.5,
    )
    with DemoStore(tmp_path, backend=MINILM, feature_dim=8) as store:
        summary = store.add(original)
    assert summary.object_name == "white mug" and summary.primitive == "cylindrical"
    assert summary.feature_dim == 8 and summary.num_points == 50 and summary.created_s == 1234.5
    assert summary.demo_id.startswith("white-mug-cylindrical-")
    assert DEMO_ID_PATTERN.fullmatch(summary.demo_id)
    with DemoStore(tmp_path) as reopened:
        stored = reopened.get(summary.demo_id)
        assert reopened.list() == [summary]
    assert stored.demo_id == summary.demo_id and stored.created_s == 1234.5
    assert_same(stored, original)
    assert stored.cloud().features.dtype == np.float16


def test_optional_arrays_stay_absent_and_created_time_is_now(tmp_path):
    store = DemoStore(tmp_path)
    before = time.time()
    summary = store.add(make_record())
    assert before <= summary.created_s <= time.time()
    stored = store.get(summary.demo_id)
    assert stored.view_index is None and stored.T_world_camera is None


def test_list_filters_by_primitive_and_object(tmp_path):
    store = DemoStore(tmp_path)
    mug = store.add(make_record(0, object_name="mug", primitive="hook", created_s=1.0))
    can = store.add(make_record(1, object_name="can", primitive="hook", created_s=2.0))
    pen = store.add(make_record(2, object_name="pen", primitive="pinch", created_s=3.0))
    assert [d.demo_id for d in store.list()] == [mug.demo_id, can.demo_id, pen.demo_id]
    assert [d.demo_id for d in store.list(primitive="hook")] == [mug.demo_id, can.demo_id]
    assert [d.demo_id for d in store.list(object_name="pen")] == [pen.demo_id]
    assert store.list(primitive="pinch", object_name="mug") == []
    with pytest.raises(BadRequestError, match="unknown primitive"):
        store.list(primitive="grab")
    ids = [demo_id for demo_id, _ in store.candidates("hook")]
    assert ids == [mug.demo_id, can.demo_id]
    np.testing.assert_array_equal(
        store.candidates("pinch")[0][1], store.get(pen.demo_id).grasp_feature
    )


def test_delete_removes_the_demo_and_its_arrays(tmp_path):
    store = DemoStore(tmp_path)
    keep = store.add(make_record(0))
    gone = store.add(make_record(1))
    store.delete(gone.demo_id)
    assert store.list() == [keep]
    with pytest.raises(NotFoundError, match=gone.demo_id):
        store.get(gone.demo_id)
    with pytest.raises(NotFoundError):
        store.delete(gone.demo_id)
    rows = sqlite3.connect(tmp_path / DB_FILENAME).execute(
        "SELECT COUNT(*) FROM arrays WHERE demo_id = ?", (gone.demo_id,)
    )
    assert rows.fetchone()[0] == 0


def test_given_id_is_kept_and_a_taken_id_is_refused(tmp_path):
    store = DemoStore(tmp_path)
    assert store.add(make_record(demo_id="my_demo-1")).demo_id == "my_demo-1"
    with pytest.raises(BadRequestError, match="already in the store"):
        store.add(make_record(1, demo_id="my_demo-1"))
    assert len(store.list()) == 1


# ---- validation -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "demo_id", ["../etc/passwd", "a/b", "..", ".hidden", "a\x00b", "", "x" * 129, "a b", "ü", 7]
)
def test_ids_with_path_tricks_are_refused_everywhere(tmp_path, demo_id):
    store = DemoStore(tmp_path)
    with pytest.raises(BadRequestError, match="invalid demo id"):
        validate_demo_id(demo_id)
    with pytest.raises(BadRequestError, match="invalid demo id"):
        store.get(demo_id)
    with pytest.raises(BadRequestError, match="invalid demo id"):
        store.delete(demo_id)
    with pytest.raises(BadRequestError, match="invalid demo id"):
        store.add(make_record(demo_id=demo_id))
    with pytest.raises(BadRequestError, match="invalid demo id"):
        store.export(tmp_path / "out.db", ids=[demo_id])
    assert store.list() == []


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(features=np.zeros((50, 8), np.float32)), "features must be float16"),
        (dict(normals_world=np.zeros((49, 3), np.float32)), "has 49 along axis 0"),
        (dict(grasp_feature=np.zeros(7, np.float32)), "has 7 along axis 0"),
        (dict(grasp=np.zeros(23, np.float32)), "grasp must have shape"),
        (dict(points_world=np.full((50, 3), np.nan, np.float32)), "NaN"),
        (dict(primitive="grab"), "unknown primitive"),
        (dict(prompt=""), "prompt"),
        (dict(object_name="x" * 129), "object_name"),
        (dict(language_feature=None), "language_feature is missing"),
        (dict(colors_rgb=[[0, 0, 0]] * 50), "NumPy array"),
    ],
)
def test_malformed_records_are_refused_with_the_problem_named(tmp_path, overrides, message):
    store = DemoStore(tmp_path)
    with pytest.raises(BadRequestError, match=message):
        store.add(make_record(**overrides))
    assert store.list() == []


def test_other_backend_is_refused_but_its_demos_stay_visible(tmp_path):
    with DemoStore(tmp_path) as any_backend:
        old = any_backend.add(make_record(backend="clip", dim=8))
    store = DemoStore(tmp_path, backend=MINILM, feature_dim=8)
    with pytest.raises(BadRequestError, match="backend 'clip' but this service runs"):
        store.add(make_record(backend="clip"))
    with pytest.raises(BadRequestError, match="dimension 16"):
        store.add(make_record(dim=16))
    assert store.list() == [old]
    assert store.get(old.demo_id).backend == "clip"
    with pytest.raises(BadRequestError, match="feature spaces differ"):
        store.get(old.demo_id, check_backend=True)
    assert store.candidates("cylindrical") == []
    export = tmp_path / "clip.lensdff"
    store.export(export)
    with pytest.raises(BadRequestError, match="backend 'clip'"):
        DemoStore(tmp_path / "other", backend=MINILM).import_(export)


# ---- export / import --------------------------------------------------------------------
def test_export_import_round_trip(tmp_path):
    source = DemoStore(tmp_path / "robot_a", backend=MINILM)
    first = source.add(make_record(0, view_index=np.zeros(50, np.int16)))
    second = source.add(make_record(1, object_name="can", primitive="pinch"))
    path = tmp_path / "share" / "demos.lensdff"
    assert sorted(source.export(path)) == sorted([first.demo_id, second.demo_id])
    assert sorted(p.name for p in path.parent.iterdir()) == ["demos.lensdff"]  # no temp left
    target = DemoStore(tmp_path / "robot_b", backend=MINILM)
    assert sorted(target.import_(path)) == sorted([first.demo_id, second.demo_id])
    for summary in (first, second):
        assert_same(target.get(summary.demo_id), source.get(summary.demo_id))
        assert target.get(summary.demo_id).created_s == summary.created_s
    with pytest.raises(BadRequestError, match="already in the store"):
        target.import_(path)
    assert len(target.list()) == 2
    subset = tmp_path / "one.lensdff"
    assert source.export(subset, ids=[second.demo_id]) == [second.demo_id]
    assert DemoStore(tmp_path / "robot_c").import_(subset) == [second.demo_id]
    with pytest.raises(NotFoundError, match="not in the store"):
        source.export(tmp_path / "none.lensdff", ids=["no-such-demo"])


def _tamper(path: Path, sql: str, params: tuple = ()) -> None:
    conn = sqlite3.connect(path)
    conn.execute(sql, params)
    conn.commit()
    conn.close()


TAMPERS = {
    "shape": ("UPDATE arrays SET shape = '[49, 3]' WHERE name = 'points_world'", "do not fit"),
    "dtype": ("UPDATE arrays SET dtype = 'float64' WHERE name = 'features'", "stored as"),
    "truncated": (
        "UPDATE arrays SET data = substr(data, 1, 10) WHERE name = 'grasp'",
        "do not fit",
    ),
    "nan": (
        "UPDATE arrays SET data = ? WHERE name = 'grasp'",
        "NaN",
        (np.full(24, np.nan, np.float32).tobytes(),),
    ),
    "pickle": (
        "UPDATE arrays SET dtype = 'object' WHERE name = 'language_feature'",
        "stored as",
    ),
    "path id": (
        "UPDATE demos SET demo_id = '../../etc' WHERE rowid = 2",
        "invalid demo id",
    ),
    "missing array": ("DELETE FROM arrays WHERE name = 'grasp_feature'", "is missing"),
    "extra array": (
        "INSERT INTO arrays SELECT demo_id, 'secret', dtype, shape, data FROM arrays "
        "WHERE name = 'grasp'",
        "unknown demo array",
    ),
    "index": ("UPDATE demos SET feature_dim = 9", "index says"),
    "schema": ("UPDATE meta SET value = '99' WHERE key = 'schema_version'", "schema version"),
    "primitive": ("UPDATE demos SET primitive = 'grab'", "unknown primitive"),
}


@pytest.mark.parametrize("name", sorted(TAMPERS))
def test_tampered_import_is_refused_and_writes_nothing(tmp_path, name):
    sql, message, *params = TAMPERS[name]
    source = DemoStore(tmp_path / "a")
    source.add(make_record(0))
    source.add(make_record(1))
    path = tmp_path / "demos.lensdff"
    source.export(path)
    _tamper(path, sql, *params)
    target = DemoStore(tmp_path / "b")
    existing = target.add(make_record(2))
    with pytest.raises(BadRequestError, match=message):
        target.import_(path)
    assert target.list() == [existing]


def test_a_file_that_is_not_a_demo_database_is_refused(tmp_path):
    store = DemoStore(tmp_path / "store")
    junk = tmp_path / "junk.lensdff"
    junk.write_bytes(b"\x80\x04K\x01." * 100)  # a pickle, not a database
    with pytest.raises(BadRequestError, match="not a"):
        store.import_(junk)
    with pytest.raises(NotFoundError):
        store.import_(tmp_path / "missing.lensdff")
    assert store.list() == []


# ---- many processes, crashes, read-only -------------------------------------------------
def _add_many(data_dir: str, worker: int, count: int) -> None:
    store = DemoStore(data_dir, backend=MINILM, feature_dim=8)
    for index in range(count):
        store.add(make_record(100 * worker + index, num_points=2000, object_name=f"obj{worker}"))
    store.close()


def test_four_concurrent_adders_then_restart_find_every_demo(tmp_path):
    workers = [SPAWN.Process(target=_add_many, args=(str(tmp_path), w, 5)) for w in range(4)]
    for process in workers:
        process.start()
    for process in workers:
        process.join(timeout=120)
        assert process.exitcode == 0
    store = DemoStore(tmp_path)
    summaries = store.list()
    assert len(summaries) == 20
    for summary in summaries:
        worker = int(summary.object_name[3:])
        seeds = [100 * worker + i for i in range(5)]
        stored = store.get(summary.demo_id)  # validates every array against the index
        matches = [
            s for s in seeds if np.array_equal(stored.grasp, make_record(s, num_points=2000).grasp)
        ]
        assert len(matches) == 1
        assert_same(
            stored, make_record(matches[0], num_points=2000, object_name=stored.object_name)
        )
    assert store._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def _stall_in_transaction(marker: str) -> None:
    Path(marker).touch()
    time.sleep(120)


def _add_and_hang(data_dir: str, marker: str) -> None:
    store = DemoStore(data_dir, _in_transaction=lambda _: _stall_in_transaction(marker))
    store.add(make_record(7, num_points=20000, dim=384, object_name="big"))


def test_process_killed_during_add_leaves_only_complete_demos(tmp_path):
    complete = DemoStore(tmp_path).add(make_record(0))
    marker = tmp_path / "in_transaction"
    child = SPAWN.Process(target=_add_and_hang, args=(str(tmp_path), str(marker)))
    child.start()
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert child.is_alive() and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(child.pid, signal.SIGKILL)  # every row written, COMMIT not yet
    child.join(timeout=30)
    assert child.exitcode == -signal.SIGKILL
    store = DemoStore(tmp_path)
    assert store.list() == [complete]
    assert_same(store.get(complete.demo_id), make_record(0))
    conn = sqlite3.connect(tmp_path / DB_FILENAME)
    assert conn.execute("SELECT COUNT(DISTINCT demo_id) FROM arrays").fetchone()[0] == 1
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert len(store.list()) == 1 and store.add(make_record(8)).demo_id  # still writable


def _drop_privileges() -> None:
    """Drop every capability, so root too obeys file modes (a no-op loss for others)."""
    header = (ctypes.c_uint32 * 2)(0x20080522, 0)  # _LINUX_CAPABILITY_VERSION_3, this pid
    data = (ctypes.c_uint32 * 6)()  # effective, permitted, inheritable x 2 words: none
    if ctypes.CDLL(None, use_errno=True).capset(header, data) != 0:
        raise OSError(ctypes.get_errno(), "capset failed")


def _read_only_checks(data_dir: str, demo_id: str, results) -> None:
    _drop_privileges()
    store = DemoStore(data_dir)
    results.put(("read_only", store.read_only))
    results.put(("list", [d.demo_id for d in store.list()]))
    results.put(("get", store.get(demo_id).grasp.tolist()))
    for verb, call in (
        ("add", lambda: store.add(make_record(1))),
        ("delete", lambda: store.delete(demo_id)),
    ):
        try:
            call()
            results.put((verb, "no error"))
        except UnavailableError as error:
            results.put((verb, error.message))


@pytest.mark.parametrize("writer_still_open", [False, True])
def test_read_only_directory_refuses_writes_clearly_and_stays_readable(tmp_path, writer_still_open):
    """Closed store: no -wal/-shm left. Open writer: they exist and hold the new demo."""
    data_dir = tmp_path / "ro"
    store = DemoStore(data_dir)
    demo_id = store.add(make_record(0)).demo_id
    if not writer_still_open:
        store.close()
    data_dir.chmod(0o555)
    (data_dir / DB_FILENAME).chmod(0o444)
    try:
        results = SPAWN.Queue()
        child = SPAWN.Process(target=_read_only_checks, args=(str(data_dir), demo_id, results))
        child.start()
        child.join(timeout=120)
        assert child.exitcode == 0
        got = dict(results.get(timeout=5) for _ in range(5))
    finally:
        data_dir.chmod(0o755)
        (data_dir / DB_FILENAME).chmod(0o644)
        store.close()
    assert got["read_only"] is True
    assert got["list"] == [demo_id]
    assert got["get"] == make_record(0).grasp.tolist()
    assert "read-only" in got["add"] and "read-only" in got["delete"]


def test_full_store_refuses_an_add_and_keeps_what_it_had(tmp_path):
    store = DemoStore(tmp_path, max_bytes=400_000)
    small = store.add(make_record(0))
    with pytest.raises(UnavailableError, match="full"):
        store.add(make_record(1, num_points=20000, dim=64))
    assert store.list() == [small]
    assert_same(store.get(small.demo_id), make_record(0))
    assert DemoStore(tmp_path).list() == [small]


def test_a_copy_of_the_store_directory_is_a_working_store(tmp_path):
    """The whole data directory can also be copied (after the store is closed)."""
    with DemoStore(tmp_path / "a") as store:
        summary = store.add(make_record(0))
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    assert DemoStore(tmp_path / "b").list() == [summary]


def test_validation_tally_persists_replaces_and_goes_with_its_demo(tmp_path):
    store = DemoStore(tmp_path)
    first, second = store.add(make_record(0)).demo_id, store.add(make_record(1)).demo_id
    assert store.validation() == {} and store.list()[0].validation_held is None
    summary = store.set_validation(first, 3, 40)
    assert (summary.validation_held, summary.validation_grasps) == (3, 40)
    store.set_validation(first, 7, 20)  # replaces, does not add up
    store.set_validation(second, 0, 10)
    store.close()
    reopened = DemoStore(tmp_path)
    assert reopened.validation() == {first: (7, 20), second: (0, 10)}
    listed = {d.demo_id: (d.validation_held, d.validation_grasps) for d in reopened.list()}
    assert listed == {first: (7, 20), second: (0, 10)}
    reopened.delete(second)
    assert reopened.validation() == {first: (7, 20)}
    # Export carries demos, not this robot's tallies.
    reopened.export(tmp_path / "out.lensdff")
    other = DemoStore(tmp_path / "other")
    assert other.import_(tmp_path / "out.lensdff") == [first]
    assert other.validation() == {}


@pytest.mark.parametrize(
    ("held", "grasps", "message"),
    [
        (5, 4, "held <= grasps"),
        (-1, 4, "held <= grasps"),
        (0, 0, "1 <= grasps"),
        (1.5, 4, "integer"),
    ],
)
def test_bad_validation_tallies_are_refused_and_change_nothing(tmp_path, held, grasps, message):
    store = DemoStore(tmp_path)
    demo_id = store.add(make_record(0)).demo_id
    store.set_validation(demo_id, 1, 2)
    with pytest.raises(BadRequestError, match=message):
        store.set_validation(demo_id, held, grasps)
    with pytest.raises(NotFoundError, match="no-such"):
        store.set_validation("no-such", 1, 2)
    assert store.validation() == {demo_id: (1, 2)}


def _old_store_checks(data_dir: str, results) -> None:
    _drop_privileges()
    store = DemoStore(data_dir)
    results.put((store.read_only, store.validation(), [d.demo_id for d in store.list()]))


def test_a_store_made_before_the_validation_table_reads_and_gains_it(tmp_path):
    data_dir = tmp_path / "old"
    store = DemoStore(data_dir)
    demo_id = store.add(make_record(0)).demo_id
    store.close()
    with sqlite3.connect(data_dir / DB_FILENAME) as conn:
        conn.execute("DROP TABLE validation")
    data_dir.chmod(0o555)
    (data_dir / DB_FILENAME).chmod(0o444)
    try:
        results = SPAWN.Queue()
        child = SPAWN.Process(target=_old_store_checks, args=(str(data_dir), results))
        child.start()
        child.join(timeout=120)
        assert child.exitcode == 0
        assert results.get(timeout=5) == (True, {}, [demo_id])
    finally:
        data_dir.chmod(0o755)
        (data_dir / DB_FILENAME).chmod(0o644)
    writable = DemoStore(data_dir)
    assert writable.set_validation(demo_id, 2, 4).validation_held == 2
