"""Upload throughput and latency of the fleet service, and that every acknowledged batch is
stored exactly once.

A fleet of vehicles uploads Data Collector batches (made in advance, not timed) concurrently
to a ``raccon fleet serve`` on 127.0.0.1 (a child process, a temporary store), one HTTP client
per thread, each batch sent once. Then a sample of the acknowledged batches is sent again
(each must be answered ``200 duplicate``), the server is stopped and the store is checked:
one database row per acknowledged id, one file per row, each file the uploaded bytes.

    python bench/fleet_load.py [--vehicles 32] [--batches-per-vehicle 10] [--rows 6000]
                               [--concurrency 16] [--db URL] [--time-limit-s 120]

The last line is ``fleet-load: N batches, X batches/s, p99 Y ms, stored-once OK``, or
``fleet-load: FAILED: ...`` (exit status 1).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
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
    latency_ms,
    make_batches,
    register,
    vehicle_ids,
    work_dir,
)


@dataclass(frozen=True)
class LoadResult:
    outcomes: list[Outcome]  # first pass, one per batch
    duplicates: list[Outcome]  # the re-sent sample
    wall_s: float  # of the first pass
    rows_before_duplicates: int
    check: StoreCheck
    warm_up_s: list[float]  # latency of the warm-up batch (not counted)

    @property
    def acked(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.acked]

    @property
    def batches_per_s(self) -> float:
        return len(self.acked) / self.wall_s

    @property
    def mb_per_s(self) -> float:
        return sum(len(o.batch.data) for o in self.acked) / self.wall_s / 1e6

    def latency_ms(self) -> dict[str, float]:
        return latency_ms([t for o in self.outcomes for t in o.latencies_s])

    def problems(self) -> list[str]:
        out = []
        not_stored = [o for o in self.outcomes if o.status != 201]
        if not_stored:
            o = not_stored[0]
            out.append(f"{len(not_stored)} of {len(self.outcomes)} uploads not answered 201 "
                       f"(e.g. {o.status} {o.answer or ''} {'; '.join(o.errors)[:200]})")
        wrong = [o for o in self.duplicates if (o.status, o.answer) != (200, "duplicate")]
        if wrong:
            out.append(f"{len(wrong)} re-sent batches not answered 200 duplicate "
                       f"(e.g. {wrong[0].status} {wrong[0].answer})")
        if self.check.rows != self.rows_before_duplicates:
            out.append(f"re-sending added rows: {self.rows_before_duplicates} -> "
                       f"{self.check.rows}")
        if self.check.rows != len({o.batch.batch_id for o in self.acked}):
            out.append(f"{self.check.rows} rows for {len(self.acked)} acknowledged batches")
        return out + self.check.problems()


def run_load(vehicles: int = 32, per_vehicle: int = 10, rows: int = 6000,
             concurrency: int = 16, db: str | None = None, time_limit_s: float = 120.0,
             duplicate_fraction: float = 0.05, seed: int = 0,
             workdir: Path | None = None) -> LoadResult:
    """Make the batches, serve a store (in ``workdir``, kept, or a temporary directory),
    upload, re-send a sample, check the store."""
    deadline = time.monotonic() + time_limit_s
    rng = np.random.default_rng(seed)
    ids = vehicle_ids(vehicles, db)
    queues = make_batches(ids, per_vehicle, rows, seed)
    # the server's first stored batch costs some 300 ms more (once per process): a vehicle
    # outside the measured fleet sends one first
    warm = f"{ids[0]}-warm-up"
    warm_up = make_batches([warm], 1, rows, seed + 1)[warm]
    with work_dir(workdir, "fleet-load-") as tmp:
        store = tmp / "store"
        tokens = register(store, db, [*ids, warm])
        with LocalServer(store, db) as server:
            up = Uploader(server.url, tokens)
            warm_s = up.run([warm_up], 1, deadline)[0].latencies_s
            t0 = time.perf_counter()
            outcomes = up.run(list(queues.values()), concurrency, deadline)
            wall_s = time.perf_counter() - t0
            acked = [o for o in outcomes if o.acked]
            rows_before = check_store(store, db, {}, ids).rows
            n_dup = min(len(acked), max(1, round(duplicate_fraction * len(acked))))
            sample = [acked[i].batch for i in rng.permutation(len(acked))[:n_dup]]
            duplicates = up.run([[b] for b in sample], concurrency, deadline)
        check = check_store(store, db, {o.batch.batch_id: o.batch.sha256 for o in acked}, ids)
    return LoadResult(outcomes, duplicates, wall_s, rows_before, check, warm_s)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=32)
    ap.add_argument("--batches-per-vehicle", type=int, default=10)
    ap.add_argument("--rows", type=int, default=6000, help="rows per batch (100 Hz)")
    ap.add_argument("--concurrency", type=int, default=16, help="uploading threads")
    ap.add_argument("--db", help="URL of a scratch database (its raccon tables are dropped "
                    "first; default: sqlite in the temporary store)")
    ap.add_argument("--time-limit-s", type=float, default=120.0)
    ap.add_argument("--duplicate-fraction", type=float, default=0.05,
                    help="share of the acknowledged batches sent again")
    args = ap.parse_args(argv)
    n = args.vehicles * args.batches_per_vehicle
    print(f"machine: {os.cpu_count()} CPUs; db: {db_kind(args.db)}")
    print(f"{n} batches ({args.vehicles} vehicles x {args.batches_per_vehicle}, {args.rows} "
          f"rows each), {args.concurrency} threads")
    res = run_load(args.vehicles, args.batches_per_vehicle, args.rows, args.concurrency,
                   args.db, args.time_limit_s, args.duplicate_fraction)
    lat = res.latency_ms()
    print("warm-up: 1 batch of a vehicle outside the fleet, not counted: "
          f"{', '.join(f'{t * 1e3:.0f}' for t in res.warm_up_s)} ms")
    print(f"acknowledged {len(res.acked)}/{n} in {res.wall_s:.2f} s: "
          f"{res.batches_per_s:.1f} batches/s, {res.mb_per_s:.2f} MB/s")
    print(f"latency ms: p50 {lat['p50']:.1f}  p95 {lat['p95']:.1f}  p99 {lat['p99']:.1f}  "
          f"max {lat['max']:.1f}")
    dup_ok = sum((o.status, o.answer) == (200, "duplicate") for o in res.duplicates)
    print(f"re-sent {len(res.duplicates)}: {dup_ok} answered 200 duplicate; rows "
          f"{res.rows_before_duplicates} -> {res.check.rows}")
    c = res.check
    print(f"store: {c.rows} rows, {c.distinct_ids} distinct ids, {c.files} files, "
          f"{len(c.lost)} lost, {len(c.partial)} partial")
    problems = res.problems()
    if problems:
        print(f"fleet-load: FAILED: {'; '.join(problems)}")
        return 1
    print(f"fleet-load: {len(res.acked)} batches, {res.batches_per_s:.1f} batches/s, "
          f"p99 {lat['p99']:.1f} ms, stored-once OK")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
