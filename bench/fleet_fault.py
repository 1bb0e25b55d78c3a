"""Crash the fleet server while vehicles upload, and check that no acknowledged batch is lost
and no partial file is left.

Uploader threads (each owning some vehicles' queues) send their batches to a
``raccon fleet serve`` on 127.0.0.1, retrying a batch on connection errors and ``5xx`` until
it is acknowledged, as a vehicle does. Meanwhile, at seeded random points of the upload's
progress, the server is killed with SIGKILL while requests are in flight, and restarted after
a short random pause on the same port and store (its start-up recovery runs each time). After
the uploads, the server is stopped, started once more (recovery) and stopped, and the store is
checked directly: (a) acknowledged batches lost (no row, or a file missing, unreadable or with
other bytes), (b) partial files left (incomplete files under ``logs/``, anything in ``tmp/``),
(c) duplicates (ids with several rows; files count against rows count), (d) kills that hit
requests in flight.

    python bench/fleet_fault.py [--vehicles 8] [--batches-per-vehicle 40] [--rows 600]
                                [--kills 5] [--concurrency 8] [--seed 0] [--db URL]
                                [--time-limit-s 180]

The last line is ``fleet-fault: K kills, A acknowledged, lost L, partial files P``; the exit
status is 1 if anything was lost or left partial (or not every batch was acknowledged, or some
were stored twice), with ``FAILED: ...`` before it.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from raccon.fleet.local import LocalServer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet_common import (  # noqa: E402
    Outcome,
    StoreCheck,
    Uploader,
    check_store,
    db_kind,
    make_batches,
    register,
    vehicle_ids,
    work_dir,
)

#: what ``raccon fleet serve`` prints when its start-up recovery removed something
RECOVERED_RE = re.compile(r"removed\s+(\d+)\s+temporary\s+files,\s+moved\s+(\d+)\s+"
                          r"unacknowledged")
#: a vehicle's patience: attempts per batch (the deadline bounds it too)
MAX_ATTEMPTS = 2000


@dataclass(frozen=True)
class FaultResult:
    kills: int
    kills_in_flight: int  # kills with at least one request in flight
    outcomes: list[Outcome]
    recovered_tmp: int  # temporary files removed by the restarts' recovery
    recovered_orphans: int  # unacknowledged log files it moved aside
    check: StoreCheck

    @property
    def acked(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.acked]

    @property
    def lost(self) -> int:
        return len(self.check.lost)

    @property
    def partial(self) -> int:
        return len(self.check.partial)

    def problems(self) -> list[str]:
        out = []
        pending = [o for o in self.outcomes if not o.acked]
        if pending:
            o = pending[0]
            out.append(f"{len(pending)} batches never acknowledged (e.g. {o.status} "
                       f"{o.answer or ''} {'; '.join(o.errors[-2:])[:200]})")
        return out + self.check.problems()


def _wait_until(cond: Callable[[], bool], deadline: float, poll_s: float = 0.002) -> bool:
    while not cond():
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def _wait_for_progress(up: Uploader, uploads: Future[list[Outcome]], mark: float,
                       deadline: float) -> bool:
    """Wait until ``mark`` batches are acknowledged; ``False`` if the uploads ended first."""
    _wait_until(lambda: up.acked.value >= mark or uploads.done(), deadline)
    return up.acked.value >= mark and not uploads.done()


def _restart(store: Path, db: str | None, port: int, deadline: float) -> LocalServer:
    """A new server on the same port and store (a few tries: the port may linger briefly)."""
    for attempt in range(5):
        try:
            return LocalServer(store, db, port=port).start(
                timeout_s=max(1.0, min(30.0, deadline - time.monotonic())))
        except RuntimeError:
            if attempt == 4 or time.monotonic() >= deadline:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def run_fault(vehicles: int = 8, per_vehicle: int = 40, rows: int = 600, kills: int = 5,
              concurrency: int = 8, seed: int = 0, db: str | None = None,
              time_limit_s: float = 180.0, workdir: Path | None = None) -> FaultResult:
    """Upload with ``kills`` server crashes, recover, check the store (see the docstring).

    The store is ``workdir/store`` (kept) or in a temporary directory.
    """
    deadline = time.monotonic() + time_limit_s
    rng = np.random.default_rng(seed)
    ids = vehicle_ids(vehicles, db)
    queues = make_batches(ids, per_vehicle, rows, seed)
    total = vehicles * per_vehicle
    # kill when this many batches are acknowledged: spread over the run, never at its very end
    marks = np.sort(rng.uniform(0.05, 0.8, kills)) * total
    done = in_flight = 0
    with work_dir(workdir, "fleet-fault-") as tmp:
        store = tmp / "store"
        tokens = register(store, db, ids)
        server = LocalServer(store, db).start()
        port = server.port
        up = Uploader(server.url, tokens, max_attempts=MAX_ATTEMPTS)
        try:
            with ThreadPoolExecutor(1, thread_name_prefix="fleet") as pool:
                uploads = pool.submit(up.run, list(queues.values()), concurrency, deadline)
                try:
                    for mark in marks:
                        if not _wait_for_progress(up, uploads, float(mark), deadline):
                            break
                        _wait_until(lambda: up.in_flight.value > 0,
                                    min(deadline, time.monotonic() + 0.2))
                        busy = up.in_flight.value
                        server.kill()
                        done += 1
                        in_flight += busy > 0
                        time.sleep(float(rng.uniform(0.05, 0.5)))
                        server = _restart(store, db, port, deadline)
                except BaseException:
                    up.stop.set()
                    raise
                outcomes = uploads.result()
        finally:
            server.stop()
        LocalServer(store, db, port=port).start().stop()  # one more recovery, after the run
        check = check_store(store, db, {o.batch.batch_id: o.batch.sha256 for o in outcomes
                                        if o.acked}, ids)
        found = RECOVERED_RE.findall(server.log.read_text()) if server.log.exists() else []
    return FaultResult(kills=done, kills_in_flight=in_flight, outcomes=outcomes,
                       recovered_tmp=sum(int(t) for t, _ in found),
                       recovered_orphans=sum(int(o) for _, o in found), check=check)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--batches-per-vehicle", type=int, default=40)
    ap.add_argument("--rows", type=int, default=600, help="rows per batch (100 Hz)")
    ap.add_argument("--kills", type=int, default=5)
    ap.add_argument("--concurrency", type=int, default=8, help="uploading threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--db", help="URL of a scratch database (its raccon tables are dropped "
                    "first; default: sqlite in the temporary store)")
    ap.add_argument("--time-limit-s", type=float, default=180.0)
    args = ap.parse_args(argv)
    n = args.vehicles * args.batches_per_vehicle
    print(f"machine: {os.cpu_count()} CPUs; db: {db_kind(args.db)}")
    print(f"{n} batches ({args.vehicles} vehicles x {args.batches_per_vehicle}, {args.rows} "
          f"rows each), {args.concurrency} threads, {args.kills} kills, seed {args.seed}")
    t0 = time.perf_counter()
    res = run_fault(args.vehicles, args.batches_per_vehicle, args.rows, args.kills,
                    args.concurrency, args.seed, args.db, args.time_limit_s)
    attempts = sum(len(o.latencies_s) for o in res.outcomes)
    late_dup = sum(o.answer == "duplicate" for o in res.acked)
    print(f"{time.perf_counter() - t0:.1f} s; acknowledged {len(res.acked)}/{n} after "
          f"{attempts} attempts ({attempts - len(res.outcomes)} retries); {late_dup} answered "
          "200 duplicate on a retry (stored, but the answer was lost in a kill)")
    print(f"start-up recovery removed {res.recovered_tmp} temporary files and moved "
          f"{res.recovered_orphans} unacknowledged log files aside")
    c = res.check
    print(f"(a) acknowledged batches lost: {res.lost}")
    print(f"(b) partial files left: {res.partial}")
    print(f"(c) duplicates: {len(c.duplicate_ids)} ids with several rows; files {c.files}, "
          f"rows {c.rows}, distinct ids {c.distinct_ids}")
    print(f"(d) kills with requests in flight: {res.kills_in_flight} of {res.kills}")
    problems = res.problems()
    if problems:
        print(f"FAILED: {'; '.join(problems)}")
    print(f"fleet-fault: {res.kills} kills, {len(res.acked)} acknowledged, lost {res.lost}, "
          f"partial files {res.partial}")
    return 1 if problems else 0


if __name__ == "__main__":
    raise SystemExit(main())
