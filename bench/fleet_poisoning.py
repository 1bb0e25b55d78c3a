"""What the retraining defences buy: attacked rows kept, and the retrained detector's quality.

A base data set and model (version 1), then a fleet of vehicles driving with it: benign trips
and trips under the closed-loop and paper-collision suites (one trip per attack). Their Data
Collector logs go into a fleet store. The drives' ground truth (attack window open or not,
how far the held V2V value is from what the preceding vehicle sent, which a
vehicle does not know) measures how many attacked rows each retraining would train on.
Two candidates are trained from the same logs: with the defences (default settings of
``raccon fleet retrain``) and without (every row, no per-vehicle cap). Both, and version 1,
are then scored on the reference rows as the gate scores them (MAE on val, benign false
positives on test) and evaluated under attack on drives of another seed (RACCON's recall on
impactful attacks, benign false positives, collisions).

    python bench/fleet_poisoning.py [--minutes 5] [--epochs 10] [--envs A,B,C]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from raccon.attacks.spec import builtin_campaign
from raccon.data.dataset import build_dataset
from raccon.evaluation.evaluate import evaluate, resolve_suites
from raccon.fleet import signing
from raccon.fleet.retrain import (
    VEHICLE_CAP,
    build_candidate,
    screen_fleet,
    signed_residuals,
    sustained_thresholds,
)
from raccon.fleet.service import Fleet
from raccon.onboard.bundle import load_bundle
from raccon.training.train import dataset_features, train_bundle
from raccon.vehicle.drive import drive
from raccon.world.environments import parse_env_list

ENVS = "highway-day-clear,city-day-clear,suburban-night-rainy"
#: a row counts as attacked when its held V2V value is forged by more than this (m/s^2)
FORGED_MPS2 = 0.1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=5.0, help="base data and trips (min)")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--envs", default=ENVS)
    ap.add_argument("--eval-minutes", type=float, default=3.0)
    args = ap.parse_args()
    t0 = time.perf_counter()
    envs = parse_env_list(args.envs)
    root = Path(tempfile.mkdtemp(prefix="raccon-poison-"))
    try:
        build_dataset(root / "data", envs, minutes=args.minutes, seed=0)
        v1 = train_bundle(root / "data", root / "v1", epochs=args.epochs)
        key, _ = signing.generate_keypair(root / "keys", "targets")
        fleet = Fleet(None, root / "store")
        fleet.init_trust([key], 1, [key], 1)  # one key for all: a benchmark, not a fleet
        fleet.publish(v1, [key])
        bundle = load_bundle(v1)
        truth: dict[str, np.ndarray] = {}
        for i, env in enumerate(envs):
            for kind, camp in (("benign", None), ("cl", builtin_campaign("closed-loop")),
                               ("pc", builtin_campaign("paper-collision"))):
                vid = f"car-{env.name[:4]}-{kind}"
                fleet.db.add_principal(vid)
                res = drive(v1, env.name, root / "logs" / vid, vid, minutes=args.minutes,
                            campaign=camp, seed=100 + 10 * i)
                for p in res.batches:
                    fleet.store_batch(vid, p.stem, p.read_bytes())
                    truth[p.stem] = res.forgery_mps2[p.name] > FORGED_MPS2
        # how many attacked rows each screening would train on (per-row ground truth)
        world = bundle.world
        base = dataset_features(root / "data")
        sustained = sustained_thresholds(signed_residuals(bundle, base), base, world.dt_s)
        for q, sus in ((100.0, None), (2.0, None), (100.0, sustained), (5.0, sustained),
                       (2.0, sustained)):
            tot = {"rows": 0, "attacked": 0, "kept": 0, "kept_attacked": 0, "benign_kept": 0,
                   "benign": 0}
            for trip in screen_fleet(fleet, bundle, world, quarantine_pct=q, sustained=sus):
                att = np.concatenate([truth[b] for b in trip.batch_ids])
                keep = trip.keep
                tot["rows"] += len(keep)
                tot["attacked"] += int(att.sum())
                tot["kept"] += int(keep.sum())
                tot["kept_attacked"] += int((keep & att).sum())
                if trip.vehicle_id.endswith("-benign"):
                    tot["benign"] += len(keep)
                    tot["benign_kept"] += int(keep.sum())
            if q == 100.0 and sus is None:
                print(f"fleet logs: {fleet.stats()['batches']} batches, {tot['rows']} rows, "
                      f"{tot['attacked']} under attack "
                      f"({100 * tot['attacked'] / tot['rows']:.1f} %)")
            print(f"screens: quarantine above {q:g} % flagged, sustained screen "
                  f"{'on' if sus else 'off'}: keeps {tot['kept']} rows "
                  f"(before the per-vehicle cap; {100 * tot['benign_kept'] / tot['benign']:.1f}"
                  f" % of the benign vehicles' rows), of which {tot['kept_attacked']} under "
                  f"attack ({100 * tot['kept_attacked'] / max(tot['kept'], 1):.2f} %; "
                  f"{100 * tot['kept_attacked'] / max(tot['attacked'], 1):.1f} % of attacked "
                  "rows)")
        print(f"undefended: keeps all {tot['rows']} rows, {tot['attacked']} under attack "
              f"({100 * tot['attacked'] / tot['rows']:.1f} %)")
        cands = {
            "defended": build_candidate(fleet, root / "data", root / "c-def",
                                        epochs=args.epochs),
            "undefended": build_candidate(fleet, root / "data", root / "c-undef",
                                          epochs=args.epochs, screen=False,
                                          vehicle_cap=1e9),
        }
        cur = cands["defended"].current_scores
        assert cur is not None
        models = {"v1": (v1, cur)} | {k: (c.path, c.scores) for k, c in cands.items()}
        suites = resolve_suites("builtin:closed-loop,builtin:paper-collision")
        print(f"\n{'model':<11} {'val MAE':>8} {'test FP%':>8} {'recall':>7} {'benign FP%':>10} "
              f"{'collisions':>10} {'runs':>5}")
        for name, (path, sc) in models.items():
            res = evaluate(path, suites, envs, seeds=(7,), duration_s=args.eval_minutes * 60,
                           examples=False)
            g = res["goals"]["raccon"]
            print(f"{name:<11} {sc['mae_mps2']:>8.4f} {sc['fp_pct']:>8.2f} "
                  f"{g['impactful_recall']:>7.3f} {g['benign_false_positive_pct']:>10.2f} "
                  f"{g['collisions']:>10d} {g['runs']:>5d}")
        fleet.close()
        print(f"\n(per-vehicle cap {VEHICLE_CAP} x base train rows; {len(envs)} environments, "
              f"{args.minutes:g} min, {args.epochs} epochs; {time.perf_counter() - t0:.0f} s)")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
