"""Shared parts of the fleet benchmarks: batches made in advance, a vehicle's uploader, and the
check of what the store holds afterwards.

Used by ``bench/fleet_load.py`` (throughput and latency), ``bench/fleet_fault.py`` (server
crashes during uploads) and ``tests/fleet/test_load_fault.py``. Traffic goes only to servers
on 127.0.0.1 that the caller started (:class:`raccon.fleet.local.LocalServer`). Every loop is
bounded by a count and by a deadline (a ``time.monotonic()`` instant, in seconds).
"""

from __future__ import annotations

import hashlib
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from itertools import zip_longest
from pathlib import Path

import httpx
import numpy as np

from raccon.fleet.db import BatchRecord
from raccon.fleet.local import synthetic_batch
from raccon.fleet.service import Fleet

#: start of every vehicle's first batch; later batches follow on, one after the other
FIRST_BATCH_UTC = datetime(2026, 12, 1, 8, 0, tzinfo=UTC)
#: the Data Collector's control rate
RATE_HZ = 100.0


@dataclass(frozen=True)
class Batch:
    """One Data Collector batch as a vehicle holds it before upload."""

    vehicle_id: str
    batch_id: str
    data: bytes
    sha256: str


def vehicle_ids(n: int, db: str | None) -> list[str]:
    """``veh-000``, ``veh-001``, ...; against a caller's database (which may hold an earlier
    run: ids are never re-issued) with a fresh tag in the name."""
    tag = "veh" if db is None else f"veh-{uuid.uuid4().hex[:6]}"
    return [f"{tag}-{i:03d}" for i in range(n)]


def db_kind(db: str | None) -> str:
    if db is None:
        return "sqlite (STORE/fleet.db in a temporary directory; WAL, synchronous=FULL)"
    return db.split(":", 1)[0]


@contextmanager
def work_dir(path: Path | None, prefix: str) -> Iterator[Path]:
    """``path`` (created; kept, to look at afterwards), or a temporary directory."""
    if path is not None:
        Path(path).mkdir(parents=True, exist_ok=True)
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        yield Path(tmp)


def make_batches(vehicles: list[str], per_vehicle: int, rows: int,
                 seed: int = 0) -> dict[str, list[Batch]]:
    """Each vehicle's queue of ``per_vehicle`` consecutive batches of ``rows`` steps at 100 Hz.

    Contents follow from ``seed``; batch ids are fresh UUIDs, as a vehicle makes them, so that
    runs against one database never collide.
    """
    rng = np.random.default_rng(seed)
    span = timedelta(seconds=rows / RATE_HZ)
    queues: dict[str, list[Batch]] = {}
    for v in vehicles:
        queue = []
        for j in range(per_vehicle):
            bid, data = synthetic_batch(v, rows=rows, seed=int(rng.integers(2**62)),
                                        start_utc=FIRST_BATCH_UTC + j * span,
                                        batch_id=str(uuid.uuid4()))
            queue.append(Batch(v, bid, data, hashlib.sha256(data).hexdigest()))
        queues[v] = queue
    return queues


def register(store: Path, db: str | None, vehicles: list[str]) -> dict[str, str]:
    """Register the vehicles in the fleet's database; returns vehicle id -> token.

    A ``db`` URL must name a scratch database: its raccon tables are dropped first (each run
    is a new fleet with a new store, and a database belongs to one store)."""
    if db is not None and not (store / ".store-id").exists():
        from raccon.fleet.db import make_engine, metadata

        engine = make_engine(db)
        metadata.drop_all(engine)
        engine.dispose()
    fleet = Fleet(db, store)
    try:
        return {v: fleet.db.add_principal(v) for v in vehicles}
    finally:
        fleet.close()


class Gauge:
    """A thread-safe integer (requests in flight, batches acknowledged)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.value = 0

    def add(self, n: int) -> None:
        with self._lock:
            self.value += n


@dataclass
class Outcome:
    """What became of one batch: its last answer and the latency of every attempt."""

    batch: Batch
    status: int | None = None  # last HTTP status; None: no answer (or never sent)
    answer: str | None = None  # "stored" / "duplicate", or the refusal's detail
    latencies_s: list[float] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def acked(self) -> bool:
        return self.status in (200, 201)


def _answer(r: httpx.Response) -> str:
    try:
        body = r.json()
    except ValueError:
        return r.text[:200]
    if isinstance(body, dict):
        return str(body.get("status") or body.get("detail"))[:200]
    return str(body)[:200]


@dataclass
class Uploader:
    """Vehicles uploading their queues, as a vehicle does: one batch after the other, each
    retried on a connection error or a ``5xx`` (short growing sleeps) until it is answered.

    ``max_attempts=1`` sends each batch once (a load measurement). Every wait ends at the
    deadline or when ``stop`` is set.
    """

    base_url: str
    tokens: dict[str, str]
    max_attempts: int = 1
    backoff_s: float = 0.02
    max_backoff_s: float = 0.25
    timeout_s: float = 30.0
    in_flight: Gauge = field(default_factory=Gauge)
    acked: Gauge = field(default_factory=Gauge)
    stop: threading.Event = field(default_factory=threading.Event)

    def put(self, client: httpx.Client, batch: Batch, deadline: float) -> Outcome:
        out = Outcome(batch)
        url = f"{self.base_url}/v1/vehicles/{batch.vehicle_id}/batches/{batch.batch_id}"
        headers = {"Authorization": f"Bearer {self.tokens[batch.vehicle_id]}",
                   "Content-Type": "application/vnd.apache.parquet"}
        for attempt in range(self.max_attempts):
            left_s = deadline - time.monotonic()
            if left_s <= 0 or self.stop.is_set():
                out.errors.append("deadline" if left_s <= 0 else "stopped")
                break
            self.in_flight.add(1)
            t0 = time.perf_counter()
            try:
                r = client.put(url, content=batch.data, headers=headers,
                               timeout=min(self.timeout_s, max(left_s, 1.0)))
            except httpx.HTTPError as err:
                out.status = None
                out.errors.append(f"{type(err).__name__}: {err}")
            else:
                out.status, out.answer = r.status_code, _answer(r)
            finally:
                out.latencies_s.append(time.perf_counter() - t0)
                self.in_flight.add(-1)
            if out.status is not None and out.status < 500:
                break  # acknowledged, or refused or denied for good: not retried
            if out.status is not None:
                out.errors.append(f"HTTP {out.status}: {out.answer}")
            if attempt + 1 < self.max_attempts:
                pause_s = min(self.backoff_s * 2**attempt, self.max_backoff_s)
                self.stop.wait(max(0.0, min(pause_s, deadline - time.monotonic())))
        if out.acked:
            self.acked.add(1)
        return out

    def run(self, queues: list[list[Batch]], concurrency: int, deadline: float) -> list[Outcome]:
        """Upload every queue: ``concurrency`` threads, each owning some of the queues (taken
        in turn, one batch of each) and one HTTP client."""
        n = max(1, min(concurrency, len(queues)))
        owned = [queues[k::n] for k in range(n)]
        with ThreadPoolExecutor(n, thread_name_prefix="vehicle") as pool:
            parts = list(pool.map(lambda qs: self._drain(qs, deadline), owned))
        return [o for part in parts for o in part]

    def _drain(self, queues: list[list[Batch]], deadline: float) -> list[Outcome]:
        order = [b for turn in zip_longest(*queues) for b in turn if b is not None]
        with httpx.Client(timeout=self.timeout_s) as client:
            return [self.put(client, b, deadline) for b in order]


def latency_ms(latencies_s: list[float]) -> dict[str, float]:
    x = np.asarray(latencies_s, dtype=float) * 1e3
    if x.size == 0:
        return {"p50": float("nan"), "p95": float("nan"), "p99": float("nan"),
                "max": float("nan")}
    p50, p95, p99 = np.percentile(x, [50, 95, 99])
    return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(x.max())}


def stored_rows(fleet: Fleet, vehicles: list[str]) -> list[BatchRecord]:
    return [r for v in vehicles for r in fleet.db.list_batches(v)]


@dataclass(frozen=True)
class StoreCheck:
    """What the store holds for a run's vehicles, against what the server acknowledged."""

    rows: int  # database rows
    distinct_ids: int  # distinct batch ids among them
    files: int  # files under logs/vehicle=<id>/
    lost: list[str]  # acknowledged, but no row, or its file missing/unreadable/other bytes
    duplicate_ids: list[str]  # ids with more than one row (the primary key forbids it)
    unacked_rows: list[str]  # rows of batches never acknowledged (an answer lost)
    partial: list[str]  # incomplete files under logs/, and anything left in tmp/

    @property
    def stored_once(self) -> bool:
        return (not self.lost and not self.duplicate_ids
                and self.rows == self.distinct_ids == self.files)

    def problems(self) -> list[str]:
        out = []
        if self.lost:
            out.append(f"{len(self.lost)} acknowledged batches lost (e.g. {self.lost[0]})")
        if self.duplicate_ids:
            out.append(f"{len(self.duplicate_ids)} batch ids with several rows")
        if not self.rows == self.distinct_ids == self.files:
            out.append(f"rows {self.rows}, distinct ids {self.distinct_ids}, "
                       f"files {self.files} differ")
        if self.partial:
            out.append(f"{len(self.partial)} partial files (e.g. {self.partial[0]})")
        return out


def _sha256_of(path: Path) -> str | None:
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return None


def check_store(store: Path, db: str | None, acked: dict[str, str],
                vehicles: list[str]) -> StoreCheck:
    """Check the store (the server stopped, or at least idle) against ``acked``: batch id ->
    sha256 of the bytes the vehicle uploaded and the server acknowledged."""
    fleet = Fleet(db, store)
    try:
        recs = stored_rows(fleet, vehicles)
        counts = Counter(r.batch_id for r in recs)
        by_id = {r.batch_id: r for r in recs}
        lost = []
        for bid, sha in acked.items():
            rec = by_id.get(bid)
            if rec is None or rec.sha256 != sha or _sha256_of(store / rec.path) != sha:
                lost.append(bid)
        files = sum(1 for v in vehicles for p in (fleet.store.logs / f"vehicle={v}").rglob("*")
                    if p.is_file())
        partial = [str(p) for p in fleet.store.partial_files()]
        partial += [str(p) for p in fleet.store.tmp.iterdir()]
    finally:
        fleet.close()
    return StoreCheck(rows=len(recs), distinct_ids=len(counts), files=files, lost=lost,
                      duplicate_ids=[b for b, c in counts.items() if c > 1],
                      unacked_rows=[b for b in counts if b not in acked], partial=partial)
