"""Two processes write one demo store at once, as two distill instances on one host that
share a data directory do: demos, validation tallies, deletions and tau, from the first
open of a store that does not exist yet."""

from __future__ import annotations

import json
import multiprocessing
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
from lensdff.distill.store import DB_FILENAME, TAU_FILE, DemoRecord, DemoStore, TauTable
from lensdff.shared.errors import LensdffError, NotFoundError

SPAWN = multiprocessing.get_context("spawn")
ROUNDS = 12  # per process: add, tally, tau, read the other's demos, delete every third
TAU_SETS = 4  # tau set this many times a round, each time checking the last one stayed
POINTS = 2000


def record(seed: int, object_name: str) -> DemoRecord:
    rng = np.random.default_rng(seed)
    return DemoRecord(
        object_name=object_name,
        prompt=f"a {object_name}",
        primitive="tripod",
        backend="embedded-minilm-v1",
        points_world=rng.normal(size=(POINTS, 3)).astype(np.float32),
        normals_world=rng.normal(size=(POINTS, 3)).astype(np.float32),
        colors_rgb=rng.integers(0, 256, (POINTS, 3), dtype=np.uint8),
        features=rng.normal(size=(POINTS, 8)).astype(np.float16),
        language_feature=rng.normal(size=8).astype(np.float32),
        grasp=rng.normal(size=24).astype(np.float32),
        grasp_joints_pre=rng.uniform(0, 1, 15).astype(np.float32),
        grasp_joints_target=rng.uniform(0, 1, 15).astype(np.float32),
        grasp_feature=rng.normal(size=8).astype(np.float32),
    )


def writer(data_dir: str, worker: int, start: Any, results: Any) -> None:
    """One 'instance': its own store and tau table on the shared directory."""
    start.wait(timeout=60)
    problems: list[str] = []
    kept: list[str] = []
    own, last = f"backend-{worker}", None
    try:
        store = DemoStore(data_dir, backend="embedded-minilm-v1")
        taus = TauTable(data_dir)
        for index in range(ROUNDS):
            summary = store.add(record(1000 * worker + index, f"obj{worker}"))
            store.set_validation(summary.demo_id, index % 5, 5)
            for step in range(TAU_SETS):
                # A write of the other process must never bring back an older value.
                if (seen := taus.read().get(own)) != last:
                    problems.append(f"tau of {own} is {seen}, set to {last}")
                last = (TAU_SETS * index + step) / 1000
                taus.set(own, last)
            for other in store.list(object_name=f"obj{1 - worker}"):
                try:
                    got = store.get(other.demo_id)  # the other may be deleting it now
                    if got.num_points != POINTS:
                        problems.append(f"{other.demo_id}: {got.num_points} points")
                except NotFoundError:
                    pass
            if index % 3 == 0:
                store.delete(summary.demo_id)
            else:
                kept.append(summary.demo_id)
        store.close()
    except LensdffError as error:
        problems.append(f"{type(error).__name__}: {error}")
    results.put((worker, kept, problems))


def test_two_processes_write_one_store_at_once(tmp_path: Path) -> None:
    data_dir = tmp_path / "shared"  # not there yet: both create it at once
    start = SPAWN.Event()
    results = SPAWN.Queue()
    workers = [
        SPAWN.Process(target=writer, args=(str(data_dir), w, start, results)) for w in (0, 1)
    ]
    for process in workers:
        process.start()
    start.set()
    outcomes = {}
    for _ in workers:
        worker, kept, problems = results.get(timeout=120)
        outcomes[worker] = kept
        assert problems == [], problems
    for process in workers:
        process.join(timeout=30)
        assert process.exitcode == 0
    store = DemoStore(data_dir)
    stored = {d.demo_id: d for d in store.list()}
    assert set(stored) == set(outcomes[0]) | set(outcomes[1])
    assert len(stored) == 2 * (ROUNDS - len(range(0, ROUNDS, 3)))
    for demo_id in stored:
        assert store.get(demo_id).num_points == POINTS
        assert stored[demo_id].validation_grasps == 5
    # Neither process lost the other's tau: each backend has its last value.
    final = (TAU_SETS * ROUNDS - 1) / 1000
    assert json.loads((data_dir / TAU_FILE).read_text()) == {
        "backend-0": final,
        "backend-1": final,
    }
    conn = sqlite3.connect(data_dir / DB_FILENAME)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        conn.close()
    store.close()
