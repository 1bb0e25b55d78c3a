"""Retraining from the fleet's logs, with a publication gate (paper section IV-D, hardened).

:func:`retrain` builds a candidate bundle from the base data set (a ``raccon data build``
directory) plus the rows of the stored Data Collector batches that pass the poisoning
defences below, recalibrates the per-environment thresholds, and publishes the candidate as
the next version only if it is no worse than the current version on the base data set's
validation split, the fixed reference set that no upload can touch.

Poisoning defences (an attacker who controls V2V messages, or a compromised vehicle, must not
be able to teach the Predictor its bias):

Screening is per trip (a vehicle's consecutive batches with continuous time), so that a
guard reaches across batch boundaries, and its residuals are the server's own: the current
version's Predictor on the features replayed from the logged inputs, never the prediction a
vehicle reports (a compromised vehicle can log anything, but cannot make forged V2V values
agree with its radar history).

1. **Detector-clean rows only.** Rows the on-board Comparator flagged, rows without a fresh
   V2V message, rows in mitigation mode, and every row within ``guard_s`` seconds of one of
   them are excluded (an attack starts before it is detected and persists after).
2. **Residual screens.** Rows whose residual ``|a_E^C - a_E^pred|`` exceeds the current
   version's threshold for their environment are excluded too, even when the persistence
   rule did not raise a flag: sub-threshold-duration spikes are where a patient attacker
   hides. So are rows where the residual's centred 5 s average exceeds what benign driving
   gives on the reference set (per environment, 1.1 x its 99.9th percentile): off board the
   whole drive is known, and averaging brings out a small sustained bias that the on-board
   Comparator, which must decide within 50 ms, cannot see under the noise.
3. **Quarantine.** A trip with more than ``quarantine_pct`` % (default 2) of its rows flagged
   by the vehicle or above the threshold on the server is an attacked trip: it is dropped
   whole, since the attack's undetected rows are in it too (``bench/fleet_poisoning.py``
   measures what each defence keeps out).
4. **Per-vehicle cap.** One vehicle contributes at most ``vehicle_cap`` x the base training
   rows (whole trips, oldest first), so one compromised vehicle cannot dominate.
5. **Validation and thresholds on the fixed reference set only.** Model selection and the
   gate use the base data set's ``val`` split, the thresholds its ``train`` and ``val``
   rows (:data:`raccon.training.thresholds.CALIBRATION_SPLITS`): the calibration reads the
   base data set's features alone, never the fleet's drives (``extra_train`` joins the
   networks' training rows only), so fleet rows cannot widen the thresholds. The gate
   judges false positives on the base data set's ``test`` rows, which neither version's
   thresholds saw (on ``val`` where it has none): on ``val``, in-sample for the thresholds,
   a version calibrated on ``val`` alone had the advantage (measured on one data set with
   the same networks: 0.126 % against 0.183 % mean on ``val``, 0.192 % against 0.073 % on
   ``test``).
6. **The gate.** Mean MAE of the default Predictor over the reference ``val`` rows must not
   exceed the current version's by more than ``mae_tolerance`` (relative), and the benign
   message-level false-positive rate on the reference ``test`` rows (each version with its
   own thresholds) must not exceed the current one's by more than ``fp_tolerance``
   percentage points. Otherwise the
   current version stays and the report says which criterion failed.
7. Uploads were already validated (schema, finite values, plausible ranges) and are
   authenticated per vehicle (:mod:`raccon.fleet.validate`, :mod:`raccon.fleet.app`).
"""

from __future__ import annotations

import json
import math
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from raccon.data.dataset import load_manifest
from raccon.fleet.db import BatchRecord
from raccon.fleet.service import Fleet
from raccon.onboard.bundle import ModelBundle, load_bundle
from raccon.training import thresholds as thr_mod
from raccon.training.train import (
    _INPUT_COLUMNS,
    TARGET,
    EnvFeatures,
    dataset_features,
    drive_features,
    predicted_comp,
    train_bundle,
    trusted_inputs_of,
)
from raccon.world.config import WorldConfig

GUARD_S = 5.0
QUARANTINE_PCT = 2.0
#: window of the sustained-residual screen (s), and the margin on its calibrated threshold
SUSTAINED_WINDOW_S = 5.0
SAFETY = 1.1
VEHICLE_CAP = 0.25
MAE_TOLERANCE = 0.02
FP_TOLERANCE_PCT = 0.1
_LOG_COLUMNS = (*_INPUT_COLUMNS, "radar_new", "time_s", TARGET, "v2v_seq", "anomaly",
                "no_comm", "mode", "pred_accel_mps2")


@dataclass
class RetrainReport:
    published: bool
    version: int | None  # the version now current
    candidate_model_version: str
    reason: str
    gate: dict[str, Any] = field(default_factory=dict)
    fleet_rows: dict[str, int] = field(default_factory=dict)
    proposed: int | None = None  # the version waiting for approval, if any

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def dilate(mask: np.ndarray, w: int) -> np.ndarray:
    """Rows within ``w`` rows of a true row (same length as ``mask``, whatever ``w``)."""
    c = np.concatenate([[0], np.cumsum(mask.astype(np.int64))])
    n = len(mask)
    i = np.arange(n)
    lo, hi = np.clip(i - w, 0, n), np.clip(i + w + 1, 0, n)
    return (c[hi] - c[lo]) > 0


def rolling_mean(x: np.ndarray, steps: int) -> np.ndarray:
    """Centred moving average over ``steps`` rows (off board, the future may be used)."""
    steps = max(1, min(steps, len(x)))
    return np.convolve(x, np.ones(steps) / steps, mode="same")


def adaptation_of(bundle: ModelBundle | None) -> dict[str, Any]:
    """:func:`train_bundle`'s settings for thresholds that adapt as ``bundle``'s trusted
    Predictor's do (fixed ones stay fixed; without a bundle, training's defaults), and for
    a trusted Predictor that reads what ``bundle``'s reads."""
    if bundle is None:
        return {}
    reads = {"trusted_inputs": trusted_inputs_of(bundle.models["trusted"])}
    a = bundle.adaptive("trusted")
    if a is None:
        return {"adapt": False, **reads}
    return {**reads, "adapt": True, "jerk_lag_s": a.jerk_lag_s,
            "jerk_reference_pct": a.jerk_reference_pct, "noise_max_scale": a.max_scale,
            "allowance_max_mps2": a.allowance_max_mps2}


def signed_residuals(bundle: ModelBundle,
                     feats: dict[str, EnvFeatures]) -> dict[str, np.ndarray]:
    """Per environment, ``a_E^C - a_E^pred`` of the bundle's default Predictor on every row."""
    name = bundle.default_predictor
    model, target = bundle.models[name], bundle.target(name)
    return {env: f.y - predicted_comp(model, f, name, target) for env, f in feats.items()}


def sustained_thresholds(residuals: dict[str, np.ndarray], feats: dict[str, EnvFeatures],
                         dt_s: float, window_s: float = SUSTAINED_WINDOW_S) -> dict[str, float]:
    """Per environment, 1.1 x the 99.9th percentile of ``|rolling mean of the signed
    residual|`` over ``window_s`` on the reference ``val`` rows (benign); ``residuals`` are
    the current version's (:func:`signed_residuals`)."""
    out = {}
    for env, f in feats.items():
        val = f.split == "val"
        if not val.any():
            continue
        m = np.abs(rolling_mean(residuals[env], int(round(window_s / dt_s))))[val]
        out[env] = SAFETY * float(np.percentile(m, 99.9))
    return out


def clean_rows(cols: dict[str, np.ndarray], threshold: float | None, dt_s: float,
               guard_s: float = GUARD_S, screen: bool = True,
               quarantine_pct: float = QUARANTINE_PCT, sustained: float | None = None,
               window_s: float = SUSTAINED_WINDOW_S, residual: np.ndarray | None = None
               ) -> tuple[np.ndarray, dict[str, int]]:
    """Mask of a batch's rows usable for training, and counts of why rows were dropped.

    Rows whose residual exceeds ``threshold``, or whose residual's centred ``window_s``
    average exceeds ``sustained`` in magnitude (a small bias: noise averages out, a bias does
    not), are dropped with their ``guard_s`` surroundings. A trip with more than
    ``quarantine_pct`` % of its rows flagged or above the threshold is dropped whole (an
    attacked trip: the attack's undetected rows are in it too). ``residual`` is the signed
    residual to screen (default: the logged ``comp - pred``). Both screens use the calibrated
    thresholds, never the adaptive widening (:mod:`raccon.onboard.comparator`), which the
    vehicle's own logged radar would set: a poisoning vehicle must not loosen its own screen
    by logging a noisier radar or a jerkier leader. A benign drive noisier than the reference
    data loses more rows, which only costs training rows. ``screen=False`` keeps every
    row (no defence: only for measuring what they buy)."""
    n = len(cols["anomaly"])
    if not screen:
        return np.ones(n, bool), {"flagged_or_mitigating": 0, "residual_screen": 0,
                                  "sustained_screen": 0, "guard": 0, "quarantined": 0,
                                  "kept": n}
    suspect = (cols["anomaly"].astype(bool) | cols["no_comm"].astype(bool)
               | (cols["mode"] != 0))
    signed = (cols[TARGET].astype(float) - cols["pred_accel_mps2"] if residual is None
              else np.asarray(residual, float))
    screened = np.abs(signed) > threshold if threshold is not None else np.zeros(n, bool)
    drift = (np.abs(rolling_mean(signed, int(round(window_s / dt_s)))) > sustained
             if sustained is not None else np.zeros(n, bool))
    bad = suspect | screened | drift
    w = int(round(guard_s / dt_s))
    if bad.any() and w > 0:  # dilate: every row within guard_s of a bad row
        near = dilate(bad, w)
    else:
        near = bad
    keep = ~near
    quarantined = 0
    # an attacked trip: many detections (benign mitigation, with its hold after every flag,
    # and message loss do not count: they would quarantine benign trips)
    detected = cols["anomaly"].astype(bool) | screened
    if n and 100.0 * detected.sum() / n > quarantine_pct:
        quarantined = int(keep.sum())
        keep = np.zeros(n, bool)
    return keep, {"flagged_or_mitigating": int(suspect.sum()), "residual_screen": int(
        (screened & ~suspect).sum()), "sustained_screen": int((drift & ~screened & ~suspect)
                                                              .sum()),
        "guard": int((near & ~bad).sum()), "quarantined": quarantined, "kept": int(keep.sum())}


def _read_batch(fleet: Fleet, rec: BatchRecord) -> dict[str, np.ndarray]:
    t = pq.read_table(fleet.store.root / rec.path, columns=list(_LOG_COLUMNS))
    return {c: t[c].to_numpy(zero_copy_only=False) for c in _LOG_COLUMNS}


@dataclass
class Trip:
    """Consecutive batches of one vehicle in one environment with continuous time (one
    drive), screened as a whole: an attack detected early in one batch has its undetected
    start at the end of the batch before."""

    vehicle_id: str
    env: str
    batch_ids: list[str]
    keep: np.ndarray  # (rows,) usable for training
    why: dict[str, int]
    features: EnvFeatures  # warm-up dropped; split "train" where kept, else "guard"


def _trips(fleet: Fleet, dt_s: float) -> list[tuple[list[BatchRecord], dict[str, np.ndarray]]]:
    out: list[tuple[list[BatchRecord], dict[str, np.ndarray]]] = []
    # ordered by vehicle, then start time; a revoked vehicle's batches are left out
    for rec in fleet.db.list_batches(active_only=True):
        cols = _read_batch(fleet, rec)
        if out:
            recs, prev = out[-1]
            if (recs[-1].vehicle_id == rec.vehicle_id and recs[-1].env == rec.env
                    and abs(cols["time_s"][0] - prev["time_s"][-1] - dt_s) < 0.5 * dt_s):
                recs.append(rec)
                out[-1] = (recs, {c: np.concatenate([prev[c], cols[c]]) for c in prev})
                continue
        out.append(([rec], cols))
    return out


def screen_fleet(fleet: Fleet, current: ModelBundle | None, world: WorldConfig,
                 guard_s: float = GUARD_S, screen: bool = True,
                 quarantine_pct: float = QUARANTINE_PCT,
                 sustained: dict[str, float] | None = None, chunk: int = 16) -> list[Trip]:
    """Every stored trip, replayed through the feature pipeline and screened.

    The residual screens use the server's own prediction, the current version's Predictor on
    the features replayed from the logged inputs, not the ``pred_accel_mps2`` a vehicle
    reports: a compromised vehicle can log anything, but not make its forged inputs agree
    with the radar history. (The vehicle's own flags are used as well: an honest vehicle's
    flags only remove more rows.)
    """
    sustained = sustained or {}
    name = None if current is None else current.default_predictor
    thresholds = {} if current is None or name is None else current.thresholds(name)
    groups = _trips(fleet, world.dt_s)
    trips: list[Trip] = []
    for lo in range(0, len(groups), chunk):
        part = groups[lo:lo + chunk]
        raws = [dict(cols, split=np.full(len(cols["time_s"]), "train")) for _, cols in part]
        feats = drive_features(raws, [recs[0].env for recs, _ in part], world,
                               noise_factor=None if current is None
                               else current.radar_noise_factor)
        for (recs, cols), f in zip(part, feats, strict=True):
            n, k0 = len(cols["time_s"]), len(cols["time_s"]) - len(f.y)
            residual = None
            env = recs[0].env
            if current is not None and name is not None:
                residual = np.zeros(n)  # warm-up rows: no prediction (never trained on)
                residual[k0:] = f.y - predicted_comp(current.models[name], f, name,
                                                     current.target(name))
            # the calibrated thresholds, not widened: a vehicle's logged radar would set the
            # widening, and a poisoning vehicle controls its logs
            keep, why = clean_rows(cols, thresholds.get(env), world.dt_s, guard_s, screen,
                                   quarantine_pct, sustained.get(env), residual=residual)
            trips.append(Trip(recs[0].vehicle_id, env, [r.batch_id for r in recs], keep, why,
                              replace(f, split=np.where(keep[k0:], "train", "guard"))))
    return trips


def fleet_drives(fleet: Fleet, current: ModelBundle | None, world: WorldConfig,
                 base_train_rows: int, guard_s: float = GUARD_S,
                 vehicle_cap: float = VEHICLE_CAP, screen: bool = True,
                 quarantine_pct: float = QUARANTINE_PCT,
                 sustained: dict[str, float] | None = None
                 ) -> tuple[list[EnvFeatures], dict[str, Any]]:
    """The stored trips as training drives (rows outside the defences marked ``guard``),
    at most ``vehicle_cap`` x ``base_train_rows`` kept rows per vehicle (whole trips,
    oldest first)."""
    cap = int(vehicle_cap * base_train_rows)
    per_vehicle: dict[str, int] = {}
    counts = {"flagged_or_mitigating": 0, "residual_screen": 0, "sustained_screen": 0,
              "guard": 0, "quarantined": 0, "kept": 0, "over_vehicle_cap": 0, "batches": 0,
              "trips": 0}
    feats: list[EnvFeatures] = []
    used: list[str] = []
    for trip in screen_fleet(fleet, current, world, guard_s, screen, quarantine_pct,
                             sustained):
        kept = int(trip.keep.sum())
        have = per_vehicle.get(trip.vehicle_id, 0)
        if have + kept > cap:
            counts["over_vehicle_cap"] += kept
            continue
        per_vehicle[trip.vehicle_id] = have + kept
        for k, v in trip.why.items():
            counts[k] += v
        counts["batches"] += len(trip.batch_ids)
        counts["trips"] += 1
        feats.append(trip.features)
        used.extend(trip.batch_ids)
    return feats, {"batches_used": used, "rows": counts, "rows_per_vehicle": per_vehicle,
                   "guard_s": guard_s, "vehicle_cap": vehicle_cap, "screen": screen,
                   "quarantine_pct": quarantine_pct, "sustained_thresholds": sustained or {},
                   "sustained_window_s": SUSTAINED_WINDOW_S,
                   "residual": "server-side, current version" if current is not None
                   else "none (no current version)"}


def reference_scores(bundle: ModelBundle, feats: dict[str, EnvFeatures],
                     split: str = "val",
                     residuals: dict[str, np.ndarray] | None = None,
                     fp_split: str | None = None) -> dict[str, float]:
    """Mean MAE (m/s^2) on ``split`` and benign message FP (%) on ``fp_split`` (default: the
    same) of a bundle's default Predictor.

    The thresholds are calibrated on the ``train`` and ``val`` rows (at most 0.5 % FP with a
    1.1 margin), so the FP there is small by construction; the gate reads it on ``test``
    (``fp_split``), which the calibration did not see. MAE is what mostly decides.
    ``residuals`` (:func:`signed_residuals` of the bundle) are computed when not given.
    """
    table = bundle.thresholds(bundle.default_predictor)
    comp = bundle.comparator(bundle.default_predictor)
    dt_s = bundle.world.dt_s
    if residuals is None:
        residuals = signed_residuals(bundle, feats)
    errs, fps = [], []
    for env, f in feats.items():
        val = f.split == split
        fp_rows = val if fp_split is None else f.split == fp_split
        if not (val.any() or fp_rows.any()):
            continue
        if env not in table:
            raise ValueError(f"bundle {bundle.version} has no threshold for {env}")
        resid = np.abs(residuals[env])
        errs.append(resid[val])
        # false positives on the residual as the thresholds see it (they may adapt)
        seen = comp.compared_residual(env, residuals[env], f.noise_nis, f.accel_change, dt_s)
        fp = thr_mod.message_fp_pct(seen, f.v2v_seq, table[env], bundle.persistence_steps,
                                    mask=fp_rows)
        if np.isfinite(fp):
            fps.append(fp)
    err = np.concatenate(errs) if errs else np.empty(0)
    if not err.size:
        raise ValueError(f"the reference data set has no {split} rows")
    return {"mae_mps2": float(np.mean(err)),
            "fp_pct": float(np.mean(fps)) if fps else 0.0}


SEED_WIDENING_CAP = 2.0
"""The most the seeds' spread may widen the MAE tolerance: this many times the one asked."""


def seed_tolerance(asked: float, spread: float | None, n: int) -> float:
    """The gate's MAE tolerance (relative) for the mean of ``n`` training runs whose MAEs
    spread by ``spread`` (relative standard deviation): the one asked for, or the mean's own
    uncertainty (``spread / sqrt(n)``) if that is larger, never more than
    :data:`SEED_WIDENING_CAP` times the one asked (unstable training, poisoned data among
    the causes, must not buy a looser gate). ``asked`` for one run, whose spread is not
    measured. The false-positive tolerance is never widened."""
    if spread is None or n < 2:
        return asked
    return min(max(asked, spread / math.sqrt(n)), SEED_WIDENING_CAP * asked)


def gate(current: dict[str, float] | None, candidate: dict[str, float],
         mae_tolerance: float = MAE_TOLERANCE,
         fp_tolerance: float = FP_TOLERANCE_PCT) -> tuple[bool, str]:
    """Whether the candidate may be published, and why (or why not)."""
    if current is None:
        return True, "no version is published yet"
    fails = []
    if candidate["mae_mps2"] > current["mae_mps2"] * (1.0 + mae_tolerance):
        fails.append(f"reference MAE {candidate['mae_mps2']:.4f} m/s^2 is worse than the "
                     f"current {current['mae_mps2']:.4f} (+{100 * mae_tolerance:g} % allowed)")
    if candidate["fp_pct"] > current["fp_pct"] + fp_tolerance:
        fails.append(f"benign false positives {candidate['fp_pct']:.2f} % are worse than the "
                     f"current {current['fp_pct']:.2f} % (+{fp_tolerance:g} points allowed)")
    if fails:
        return False, "; ".join(fails)
    return True, (f"reference MAE {candidate['mae_mps2']:.4f} m/s^2 (current "
                  f"{current['mae_mps2']:.4f}), benign FP {candidate['fp_pct']:.2f} % "
                  f"(current {current['fp_pct']:.2f} %)")


@dataclass
class Candidate:
    """A candidate bundle trained from the base data set plus the fleet's clean rows.

    Trained with each seed of ``seeds``: ``seed_scores`` are each seed's val scores,
    ``scores`` their mean (what the gate judges), and ``path``/``bundle`` the model of the
    seed whose MAE is the median (the one that would be published: a typical run, not the
    luckiest, whose val score would flatter it)."""

    path: Path
    bundle: ModelBundle
    current: ModelBundle | None
    scores: dict[str, float]
    current_scores: dict[str, float] | None
    provenance: dict[str, Any]
    reference: str
    test_scores: dict[str, dict[str, float] | None] = field(default_factory=dict)
    seed_scores: list[dict[str, Any]] = field(default_factory=list)
    seed: int = 0
    """The seed of the run in ``path``."""

    def mae_spread(self) -> float | None:
        """The seeds' MAE spread (sample standard deviation over the mean); None for one."""
        maes = [float(r["mae_mps2"]) for r in self.seed_scores]
        if len(maes) < 2:
            return None
        return float(np.std(maes, ddof=1) / np.mean(maes))

    def fp_spread(self) -> float | None:
        """The seeds' spread of benign false positives (sample standard deviation, points);
        None for one seed."""
        fps = [float(r["fp_pct"]) for r in self.seed_scores]
        return float(np.std(fps, ddof=1)) if len(fps) >= 2 else None


def build_candidate(fleet: Fleet, data_dir: Path, out_dir: Path, *, epochs: int = 30,
                    seed: int = 0, guard_s: float = GUARD_S, vehicle_cap: float = VEHICLE_CAP,
                    screen: bool = True, quarantine_pct: float = QUARANTINE_PCT,
                    progress: Callable[[float], None] | None = None,
                    seeds: int = 1) -> Candidate:
    """Train a candidate into ``out_dir`` with ``seeds`` seeds (``seed``, ``seed + 1``, ...)
    and score it and the current version: MAE on ``val``, false positives on ``test`` (on
    ``val`` without test rows; see :class:`Candidate`)."""
    if not (isinstance(seeds, int) and seeds >= 1):
        raise ValueError(f"seeds: got {seeds!r}; must be a whole number, at least 1")
    data_dir = Path(data_dir)
    manifest = load_manifest(data_dir)
    world = WorldConfig.model_validate(manifest["world"])
    cur_dir = fleet.current_bundle_dir()
    current = load_bundle(cur_dir) if cur_dir is not None else None
    base = dataset_features(data_dir)  # once: screens, training and both scorings use it
    base_train = sum(int((f.split == "train").sum()) for f in base.values())
    cur_res = signed_residuals(current, base) if current is not None else None
    sustained = (sustained_thresholds(cur_res, base, world.dt_s)
                 if cur_res is not None and screen else None)
    extra, provenance = fleet_drives(fleet, current, world, base_train, guard_s, vehicle_cap,
                                     screen, quarantine_pct, sustained)
    trained: list[tuple[Path, ModelBundle, dict[str, np.ndarray]]] = []
    adaptation = adaptation_of(current)  # the candidate's thresholds adapt as the current's
    for k in range(seeds):
        def part(f: float, _k: int = k) -> None:
            if progress is not None:
                progress((_k + f) / seeds)

        out = Path(out_dir) if seeds == 1 else Path(out_dir) / f"seed-{seed + k}"
        path = train_bundle(data_dir, out, epochs=epochs, seed=seed + k, progress=part,
                            extra_train=extra, provenance=provenance, feats=base,
                            **adaptation)
        bundle = load_bundle(path)
        trained.append((path, bundle, signed_residuals(bundle, base)))
    has_test = any((f.split == "test").any() for f in base.values())
    # the gate's FP on the held-out test rows, which neither version's thresholds saw (the
    # thresholds are calibrated on train and val); on val where the data set has no test rows
    fp_split = "test" if has_test else None

    def scores(bundle: ModelBundle | None, res: dict[str, np.ndarray] | None,
               split: str) -> dict[str, float] | None:
        if bundle is None or (split == "test" and not has_test):
            return None
        return reference_scores(bundle, base, split, res,
                                fp_split if split == "val" else None)

    per_seed: list[dict[str, Any]] = []
    for k, (_, bundle, res) in enumerate(trained):
        val = scores(bundle, res, "val")
        assert val is not None
        per_seed.append({"seed": seed + k, **val})
    mean = {key: float(np.mean([r[key] for r in per_seed]))
            for key in per_seed[0] if key != "seed"}
    # the run of median MAE (with an even number, the one closest to the mean): typical
    median = min(range(seeds), key=lambda k: (
        abs(per_seed[k]["mae_mps2"] - float(np.median([r["mae_mps2"] for r in per_seed])))
        if seeds % 2 else abs(per_seed[k]["mae_mps2"] - mean["mae_mps2"]), k))
    path, candidate, cand_res = trained[median]
    return Candidate(path, candidate, current, mean, scores(current, cur_res, "val"),
                     provenance,
                     f"{data_dir} {'MAE on val, FP on test' if has_test else 'val split'} "
                     f"({manifest['content_sha256'][:12]})",
                     {"candidate": scores(candidate, cand_res, "test"),
                      "current": scores(current, cur_res, "test")}, per_seed, seed + median)


def retrain(fleet: Fleet, data_dir: Path, keys: list[Path], *, epochs: int = 30, seed: int = 0,
            guard_s: float = GUARD_S, vehicle_cap: float = VEHICLE_CAP,
            quarantine_pct: float = QUARANTINE_PCT,
            mae_tolerance: float = MAE_TOLERANCE, fp_tolerance: float = FP_TOLERANCE_PCT,
            expiry_days: float | None = None, now: datetime | None = None,
            progress: Callable[[float], None] | None = None,
            seeds: int = 1) -> RetrainReport:
    """Train a candidate from the base data set and the fleet's logs; publish it if it passes.

    With ``seeds`` above 1 the gate judges the mean of the seeds' val scores, with an MAE
    tolerance of at least the mean's measured uncertainty (:func:`seed_tolerance`), and the
    run that would be published must pass on its own as well: one lucky or unlucky training
    run decides nothing. A candidate that passes is proposed, signed with the targets
    ``keys``; it is published once the proposal has its threshold of signatures (at once if
    ``keys`` suffice, else when a release key approves it: ``raccon fleet approve``)."""
    repo = fleet.repo()
    repo.signers(keys)  # fail before the long part
    repo.refuse_pending()
    work = fleet.store.tmp / f"candidate-{uuid.uuid4().hex}"
    try:
        cand = build_candidate(fleet, data_dir, work, epochs=epochs, seed=seed,
                               guard_s=guard_s, vehicle_cap=vehicle_cap,
                               quarantine_pct=quarantine_pct, progress=progress, seeds=seeds)
        tolerance = seed_tolerance(mae_tolerance, cand.mae_spread(), seeds)
        ok, why = gate(cand.current_scores, cand.scores, tolerance, fp_tolerance)
        published = next(r for r in cand.seed_scores if r["seed"] == cand.seed)
        if ok and seeds > 1:  # and the run that would be published, on its own
            ok_run, why_run = gate(cand.current_scores, published, tolerance, fp_tolerance)
            if not ok_run:
                ok, why = False, f"the run of seed {published['seed']}: {why_run}"
        if seeds > 1:
            why = (f"{why} (mean of {seeds} seeds; MAE spread {cand.mae_spread():.1%}, "
                   f"tolerance {tolerance:.1%})")
        prov = cand.provenance
        report = {"candidate": cand.scores, "current": cand.current_scores,
                  "current_model_version": None if cand.current is None
                  else cand.current.version,
                  "seeds": cand.seed_scores, "published_seed": published["seed"],
                  "published_run": published, "mae_spread": cand.mae_spread(),
                  "mae_tolerance": tolerance, "mae_tolerance_asked": mae_tolerance,
                  "fp_spread_pct": cand.fp_spread(), "fp_tolerance_pct": fp_tolerance,
                  "reference": cand.reference, "test_split": cand.test_scores,
                  "fleet": {k: v for k, v in prov.items() if k != "batches_used"}}
        fleet_rows = dict(prov["rows"])
        if not ok:
            latest = fleet.db.latest_version()
            return RetrainReport(False, None if latest is None else int(latest["version"]),
                                 cand.bundle.version, f"not published: {why}", report,
                                 fleet_rows)
        used = len(prov["batches_used"])
        prop = fleet.publish(cand.path, keys, expiry_days=expiry_days, now=now,
                             source=f"retrain of {used} batches + {data_dir}",
                             public_source=f"retrain of {used} batches + "
                                           f"{Path(data_dir).name}", report=report)
        assert prop.release is not None
        if prop.complete:
            return RetrainReport(True, int(prop.release["version"]), cand.bundle.version,
                                 f"published: {why}", report, fleet_rows)
        latest = fleet.db.latest_version()
        return RetrainReport(False, None if latest is None else int(latest["version"]),
                             cand.bundle.version,
                             f"proposed as version {prop.release['version']}, waiting for "
                             f"approval ({prop.describe()}): {why}", report, fleet_rows,
                             proposed=int(prop.release["version"]))
    finally:
        shutil.rmtree(work, ignore_errors=True)


def report_json(rep: RetrainReport) -> str:
    return json.dumps(rep.to_json(), indent=1, default=str)
