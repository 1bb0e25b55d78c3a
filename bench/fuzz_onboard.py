"""Fuzz the on-board runtime at scale: millions of hostile messages and sensor samples.

Four sections (see :mod:`raccon.onboard.fuzz`): hostile observation rows straight into
``OnboardRuntime.step`` (open loop, ``raccon`` and ``degrade_acc``), corrupted sensor rows into
a RACCON-driven closed loop, hostile messages through the world's channel and receiver from a
fuzzing attack mechanism (the public attack API), and crafted messages written into the ego's
receive queue between steps (kernel level: send times, floods, arbitrary sequence numbers).
Each section runs all its classes in one batch of scenarios (24 per class at ``--scale 1``,
60 s each, over the bundle's environments, about half behind a stop-and-go leader).

Needs a model bundle; without ``--model`` it builds a small data set over every environment
and trains a quick bundle first (torch needed for that), as ``bench/onboard.py`` does.

    python bench/fuzz_onboard.py [--model DIR] [--seed S] [--scale X] [--duration S]
    python bench/fuzz_onboard.py --model DIR --repro KEY   # rerun one failing row alone

Prints the per-class table (tried, accepted, crashes, non-finite commands, out-of-limit
commands, collisions, standstills, fault stops), the totals, each failure's row key (for
``--repro``) and, last, the total time. Exits 1 if any failure column is non-zero. A
standstill (stopped for more than 5 s behind a moving leader 30 m ahead) is a failure, a
lockout, when the vehicle's sensors were valid (and had been for 1 s); stopping while a
sensor is in fault is the designed fault response (decelerate until it recovers, as a
minimal-risk manoeuvre does) and is counted apart, as ``fault_stops``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from raccon.onboard import fuzz
from raccon.onboard.bundle import load_bundle
from raccon.onboard.runtime import STRATEGY_DEGRADE, STRATEGY_RACCON
from raccon.world import layout as lay

#: scenarios per class at --scale 1
ROWS_PER_CLASS = 24


def _quick_bundle(tmp: Path) -> Path:
    from raccon.data.dataset import build_dataset
    from raccon.training.train import train_bundle
    from raccon.world.environments import parse_env_list

    tmp.mkdir(parents=True, exist_ok=True)
    build_dataset(tmp / "ds", parse_env_list("all"), minutes=2.0)
    return train_bundle(tmp / "ds", tmp / "model", epochs=5)


def _repro(model: Path, key: str, duration_s: float, mode: str) -> int:
    bundle = load_bundle(model)
    row = fuzz.FuzzRow.parse(key)
    results, res = fuzz.reproduce(bundle, row, duration_s, mode)
    print(fuzz.format_table(results))
    K = res.metrics[0]
    print(f"steps {int(K[lay.K_STEPS])}  collided {bool(K[lay.K_COLLIDED])} at "
          f"{K[lay.K_COLLISION_T]:.2f} s  min gap {K[lay.K_MIN_GAP]:.3f} m")
    for r in results:
        for ex in r.examples:
            print("  ", {k: v for k, v in ex.items() if k != "obs"})
    return 1 if any(r.failures for r in results) else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, help="model bundle (default: train a quick one)")
    ap.add_argument("--keep-model", type=Path, metavar="DIR",
                    help="without --model: train the quick bundle into DIR and keep it (so a "
                         "failing row can be rerun with --model DIR --repro KEY)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale", type=float, default=1.0,
                    help=f"scenarios per class = {ROWS_PER_CLASS} x scale (at least 3)")
    ap.add_argument("--duration", type=float, default=60.0, help="drive length (s)")
    ap.add_argument("--sections", default=",".join(fuzz.SECTIONS))
    ap.add_argument("--closed-modes", default=STRATEGY_RACCON,
                    help=f"closed-loop runtime modes ({STRATEGY_RACCON},{STRATEGY_DEGRADE})")
    ap.add_argument("--repro", metavar="KEY", help="rerun one row (a key printed below a "
                    "failure) and print what happened")
    args = ap.parse_args(argv)
    if not args.scale > 0 or not args.duration > 0:
        ap.error("--scale and --duration must be positive")
    sections = [s for s in args.sections.split(",") if s]
    modes = [m for m in args.closed_modes.split(",") if m]
    for s in sections:
        if s not in fuzz.SECTIONS:
            ap.error(f"--sections: unknown section {s!r}; expected some of {fuzz.SECTIONS}")
    for m in modes:
        if m not in (STRATEGY_RACCON, STRATEGY_DEGRADE):
            ap.error(f"--closed-modes: unknown mode {m!r}")
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        if args.model is None:
            print("building a quick bundle (no --model given) ...", flush=True)
            t0 = time.perf_counter()
            model = _quick_bundle(args.keep_model or Path(d))
            print(f"  done in {time.perf_counter() - t0:.1f} s", flush=True)
        else:
            model = args.model
        if args.repro:
            return _repro(model, args.repro, args.duration, modes[0])
        bundle = load_bundle(model)
        rows = max(3, int(round(ROWS_PER_CLASS * args.scale)))
        print(f"bundle {bundle.version}: {len(fuzz.bundle_envs(bundle))} environments; "
              f"{rows} scenarios per class, {args.duration:g} s each, seed {args.seed}",
              flush=True)

        def progress(section: str, seconds: float) -> None:
            print(f"  {section:14s} {seconds:7.1f} s", flush=True)

        results, warns = fuzz.run_fuzz(bundle, np.random.default_rng(args.seed), rows,
                                       args.duration, sections, modes, progress)
    print()
    print(fuzz.format_table(results))
    print()
    generated = sum(r.tried for r in results if r.loop != "open" or r.mode == STRATEGY_RACCON)
    through = sum(r.tried for r in results)
    messages = sum(r.tried for r in results if r.loop in ("closed-mech", "closed-queue"))
    print(f"hostile items generated: {generated}  (messages through the world's receiver: "
          f"{messages}; observation rows and sensor samples: {generated - messages})")
    print(f"hostile items through a runtime step (the open loop feeds both modes): {through}")
    failing = [r for r in results if r.failures]
    for col in fuzz.FAILURE_COLUMNS:
        print(f"  {col:13s} {sum(getattr(r, col) or 0 for r in results)}")
    print(f"  (fault_stops  {sum(r.fault_stops or 0 for r in results)}: stood still during a "
          "sensor fault, the designed fault response; not a failure)")
    for w in warns:
        print(f"warning seen: {w}")
    if failing:
        print(f"\n{len(failing)} classes with failures; rerun one row with "
              f"--model DIR --repro KEY --duration {args.duration:g}:")
        for r in failing:
            print(f"  {r.loop}/{r.mode}/{r.name}:")
            for err in r.errors:
                print(f"    error: {err}")
            for ex in r.examples:
                detail = {k: v for k, v in ex.items() if k not in ("obs", "row")}
                print(f"    {ex['row']}  {detail}")
    print(f"\ntotal time: {time.perf_counter() - t_start:.1f} s")
    return 1 if failing else 0


if __name__ == "__main__":
    sys.exit(main())
