"""The fleet server's memory and honest throughput while 16 vehicles upload decompression bombs.

A ``raccon fleet serve`` on 127.0.0.1 (a child process, a temporary store). First the
baseline, in the same run: honest vehicles upload Data Collector batches, one thread each,
alone. Then the same honest load while 16 hostile vehicles each upload, again and again,
a 1 MB batch whose page decompresses to 1 GiB (``tests/fleet/hostile.py``), one upload in
flight each; a vehicle turned away (``429``) tries again a second later (one that ignores
``429`` floods the server with requests, which is a proxy's to limit). Printed: the
honest batches/s of both phases and their ratio, how the bombs were answered, and the
peak memory (``VmHWM``) of the server process and of its validation workers.

    python bench/fleet_hostile.py [--honest 4] [--batches 10] [--rows 6000] [--bombs 16]

Needs the fleet extra and fastparquet (the dev extra) to build the bombs.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import httpx

from raccon.fleet.local import LocalServer, synthetic_batch
from raccon.fleet.service import Fleet

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.fleet.hostile import decompression_bomb  # noqa: E402


def _vm_hwm(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def _children(pid: int) -> list[int]:
    """The children of every thread of ``pid`` (a pool's workers are its thread's)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _honest(url: str, tokens: dict[str, str], batches: int, rows: int) -> tuple[int, float]:
    """Every honest vehicle uploads ``batches`` batches, one thread each: (stored, seconds)."""
    work = {v: [synthetic_batch(v, rows=rows, seed=i + int(time.time() * 1000) % 100_000)
                for i in range(batches)] for v in tokens}
    stored = Counter[int]()

    def run(v: str) -> None:
        with httpx.Client(timeout=120) as c:
            for bid, data in work[v]:
                r = c.put(f"{url}/v1/vehicles/{v}/batches/{bid}", content=data,
                          headers={"Authorization": f"Bearer {tokens[v]}"})
                stored[r.status_code] += 1

    t0 = time.perf_counter()
    threads = [threading.Thread(target=run, args=(v,)) for v in tokens]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return stored[201], time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--honest", type=int, default=4)
    ap.add_argument("--batches", type=int, default=10)
    ap.add_argument("--rows", type=int, default=6000)
    ap.add_argument("--bombs", type=int, default=16)
    ap.add_argument("--bomb-mib", type=int, default=1024,
                    help="what a bomb decompresses to (180: just under a worker's cap, so "
                         "that it is decompressed in full there)")
    args = ap.parse_args()
    import tempfile

    with tempfile.TemporaryDirectory(prefix="raccon-hostile-") as tmp:
        store = Path(tmp) / "store"
        honest = [f"honest-{i}" for i in range(args.honest)]
        hostile = [f"hostile-{i}" for i in range(args.bombs)]
        fleet = Fleet(None, store)
        try:
            tokens = {v: fleet.db.add_principal(v) for v in honest + hostile}
        finally:
            fleet.close()
        bombs = {v: decompression_bomb(v, args.bomb_mib << 20, lie=True) for v in hostile}
        with LocalServer(store, extra_args=("--quota-batches", "100000",
                                            "--quota-mb", "100000")) as server:
            assert server.proc is not None
            pid = server.proc.pid
            honest_tokens = {v: tokens[v] for v in honest}
            _honest(server.url, honest_tokens, 1, args.rows)  # warm-up: the validators start
            n0, s0 = _honest(server.url, honest_tokens, args.batches, args.rows)
            base_rate = n0 / s0
            stop = threading.Event()
            answers = Counter[int]()

            def attack(v: str) -> None:
                bid, data = bombs[v]
                with httpx.Client(timeout=120) as c:
                    while not stop.is_set():
                        r = c.put(f"{server.url}/v1/vehicles/{v}/batches/{bid}",
                                  content=data, headers={"Authorization": f"Bearer {tokens[v]}"})
                        answers[r.status_code] += 1
                        if r.status_code == 429:  # turned away: it tries again a second later
                            stop.wait(1.0)

            attackers = [threading.Thread(target=attack, args=(v,)) for v in hostile]
            for t in attackers:
                t.start()
            worker_peak = 0
            sampler_stop = threading.Event()

            def sample() -> None:
                nonlocal worker_peak
                while not sampler_stop.is_set():
                    for c in _children(pid):
                        worker_peak = max(worker_peak, _vm_hwm(c))
                    time.sleep(0.05)

            sampler = threading.Thread(target=sample)
            sampler.start()
            time.sleep(1.0)
            n1, s1 = _honest(server.url, honest_tokens, args.batches, args.rows)
            stop.set()
            for t in attackers:
                t.join()
            sampler_stop.set()
            sampler.join()
            server_peak = _vm_hwm(pid)
    rate = n1 / s1
    print(f"honest uploads alone (after a warm-up): {n0} stored in {s0:.2f} s, "
          f"{base_rate:.1f} batches/s")
    print(f"beside {args.bombs} vehicles sending {args.bomb_mib} MiB bombs: {n1} stored in "
          f"{s1:.2f} s, "
          f"{rate:.1f} batches/s")
    print(f"ratio (with bombs / alone): {rate / base_rate:.2f}")
    print(f"bombs answered: {dict(sorted(answers.items()))} (422 refused as a bomb, 429 "
          "turned away: too many refused, or uploads in flight)")
    print(f"peak memory: server process {server_peak / 2**20:.0f} MiB, a validation worker "
          f"{worker_peak / 2**20:.0f} MiB")


if __name__ == "__main__":
    main()
