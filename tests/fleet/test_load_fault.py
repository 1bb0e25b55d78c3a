"""Small runs of the fleet benchmarks (``bench/fleet_load.py``, ``bench/fleet_fault.py``) that
check behaviour, not speed: every acknowledged batch is stored once with its bytes, duplicates
add nothing, SIGKILLed servers lose nothing acknowledged and leave no partial file, and the
start-up recovery removes what a crash between the file write and the row commit leaves.

Each test starts real ``raccon fleet serve`` child processes on 127.0.0.1.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import time
import uuid
from pathlib import Path
from types import ModuleType

import httpx

from raccon.fleet.local import LocalServer, synthetic_batch
from raccon.fleet.service import Fleet
from raccon.fleet.store import STALE_S, FileStore

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _bench(name: str) -> ModuleType:
    """A module of ``bench/`` (not a package), registered so its dataclasses resolve."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCH / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _file_shas(store: Path) -> dict[str, tuple[str, str]]:
    """Batch id -> (sha256 in its row, sha256 of its file), read directly from the store."""
    fleet = Fleet(None, store)
    try:
        return {r.batch_id: (r.sha256, hashlib.sha256((store / r.path).read_bytes()).hexdigest())
                for r in fleet.db.list_batches()}
    finally:
        fleet.close()


def test_load_stores_every_batch_once(tmp_path: Path) -> None:
    res = _bench("fleet_load").run_load(vehicles=6, per_vehicle=5, rows=600, concurrency=6,
                                        duplicate_fraction=0.2, time_limit_s=60,
                                        workdir=tmp_path)
    assert len(res.outcomes) == 30
    assert [o.status for o in res.outcomes] == [201] * 30
    assert {o.answer for o in res.outcomes} == {"stored"}
    uploaded = {o.batch.batch_id: o.batch.sha256 for o in res.outcomes}
    assert len(uploaded) == 30
    assert len(res.duplicates) == 6
    assert all((o.status, o.answer) == (200, "duplicate") for o in res.duplicates)
    assert res.rows_before_duplicates == res.check.rows == 30
    assert res.check.stored_once and res.problems() == []
    shas = _file_shas(tmp_path / "store")
    shas = {b: s for b, s in shas.items() if b in uploaded}  # leaves out the warm-up batch
    assert shas == {b: (sha, sha) for b, sha in uploaded.items()}


def test_killed_server_loses_no_acknowledged_batch(tmp_path: Path) -> None:
    res = _bench("fleet_fault").run_fault(vehicles=4, per_vehicle=10, rows=600, kills=2,
                                          concurrency=4, seed=1, time_limit_s=60,
                                          workdir=tmp_path)
    assert res.kills == 2
    assert all(o.acked for o in res.outcomes) and len(res.outcomes) == 40
    assert res.lost == 0 and res.partial == 0
    assert res.check.rows == res.check.distinct_ids == res.check.files == 40
    assert res.check.duplicate_ids == [] and res.check.unacked_rows == []
    shas = _file_shas(tmp_path / "store")
    assert shas == {o.batch.batch_id: (o.batch.sha256,) * 2 for o in res.outcomes}
    assert res.problems() == []


def test_start_up_recovery_removes_what_a_crash_leaves(tmp_path: Path) -> None:
    """A crash after the file is renamed into ``logs/`` but before its row commits leaves an
    unreferenced complete file; one before the rename leaves a file in ``tmp/``. Recovery
    removes both kinds and keeps every file a row refers to."""
    store = tmp_path / "store"
    fleet = Fleet(None, store)
    try:
        token = fleet.db.add_principal("veh-001")
        kept_id, kept_data = synthetic_batch("veh-001", seed=1)
        kept = store / fleet.store_batch("veh-001", kept_id, kept_data).record.path
    finally:
        fleet.close()
    temp = store / "tmp" / f"{uuid.uuid4().hex}.part"
    temp.write_bytes(kept_data[: len(kept_data) // 2])
    staging = store / "tmp" / f"model-{uuid.uuid4().hex}"  # an abandoned publish (a day old)
    staging.mkdir()
    (staging / "weights.npz").write_bytes(b"half a model")
    day_ago = time.time() - STALE_S - 60
    os.utime(staging, (day_ago, day_ago))
    fresh = store / "tmp" / f"model-{uuid.uuid4().hex}"  # a publish running beside the server
    fresh.mkdir()
    orphan_id, orphan_data = synthetic_batch("x", seed=2)
    orphan = store / "logs" / "vehicle=x" / "day=2026-12-01" / f"{orphan_id}.parquet"
    orphan.parent.mkdir(parents=True)
    orphan.write_bytes(orphan_data)
    assert FileStore(store).partial_files() == []  # the orphan is complete Parquet

    with LocalServer(store) as server:
        assert not temp.exists() and not staging.exists() and not orphan.exists()
        assert list((store / "tmp").iterdir()) == [fresh]
        assert kept.read_bytes() == kept_data
        r = httpx.put(f"{server.url}/v1/vehicles/veh-001/batches/{kept_id}", content=kept_data,
                      headers={"Authorization": f"Bearer {token}"}, timeout=30)
        assert (r.status_code, r.json()["status"]) == (200, "duplicate")
    log = " ".join(server.log.read_text().split())  # rich may wrap the line
    assert "removed 2 temporary files, moved 1 unacknowledged log files" in log
    assert (store / "orphans" / orphan.relative_to(store / "logs")).read_bytes() == orphan_data
    assert _file_shas(store) == {kept_id: (hashlib.sha256(kept_data).hexdigest(),) * 2}
