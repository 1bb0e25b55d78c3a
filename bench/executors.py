"""Scaling of a campaign over workers: one process, local processes, a Ray cluster.

The same campaign (``builtin:taxonomy`` x environments, naive CACC, no traces) through
:func:`~raccon.evaluation.campaign.run_campaign` on each executor; the baseline, measured in
the same run, is one worker in this process. Each executor runs the campaign once to warm up
(start its processes or Ray workers, load the compiled kernels), then once timed; the runs
are checked to be the same, bit for bit, as the baseline's.

    python bench/executors.py [--minutes M] [--envs LIST] [--workers 1,2] [--no-ray]

Needs the ray extra for the Ray rows (``pip install -e ".[ray]"``); a local Ray cluster of
that many CPUs is started for each row.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

from raccon.attacks.spec import builtin_campaign
from raccon.evaluation.campaign import run_campaign
from raccon.world.environments import parse_env_list
from raccon.world.executor import RayShards, Shards


def _timed(run: Callable[[], dict[str, Any]]) -> tuple[float, dict[str, Any]]:
    run()  # warm-up: workers started, kernels loaded
    t0 = time.perf_counter()
    res = run()
    return time.perf_counter() - t0, res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--envs", default="all")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    campaign = builtin_campaign("taxonomy")
    envs = parse_env_list(args.envs)
    counts = [int(x) for x in args.workers.split(",")]

    def campaign_on(pool: Shards) -> Callable[[], dict[str, Any]]:
        return lambda: run_campaign(campaign, envs, "naive_cacc", seeds=(0,),
                                    duration_s=args.minutes * 60.0, workers=pool)

    with Shards(1) as one:
        base_s, base = _timed(campaign_on(one))
    if base["runs"] is None:
        raise SystemExit("the campaign is too large to compare its runs in memory; fewer "
                         "--envs or --minutes")
    reference = json.dumps(base["runs"], sort_keys=True)
    n = base["n_runs"]
    print(f"campaign: {n} runs ({len(campaign.attacks)} attacks + benign x {len(envs)} "
          f"environments), {args.minutes:g} min each, naive CACC")
    print(f"baseline, 1 worker in this process: {base_s:.2f} s ({n / base_s:.1f} runs/s)")
    rows: list[tuple[str, float]] = []
    for w in counts:
        pools: list[tuple[str, Callable[[], Shards]]] = [
            (f"local x{w}" + (" (this process)" if w == 1 else " processes"),
             lambda w=w: Shards(w))]
        if not args.no_ray:
            pools.append((f"ray x{w} (local cluster)", lambda w=w: RayShards(workers=w)))
        for name, make in pools:
            with make() as pool:
                secs, res = _timed(campaign_on(pool))
            same = json.dumps(res["runs"], sort_keys=True) == reference
            rows.append((name, secs))
            print(f"{name}: {secs:.2f} s, speed-up over the baseline {base_s / secs:.2f}x, "
                  f"runs {'identical' if same else 'DIFFERENT'} to the baseline's")
            if not same:
                raise SystemExit(f"{name}: the runs differ from the baseline's")


if __name__ == "__main__":
    main()
