"""Paper section XI, "Detector Subversion" (Table VIII), open loop.

For each threshold of Table VIII and each attack frequency (continuous, cluster 5 s every
20 s, discrete one message every 2 s), falsified accelerations with a constant bias ``b`` and
with ``b*sin(0.5 t)`` are driven over a grid of ``b`` (once, open loop: see
:mod:`raccon.experiments.thresholds`), and every threshold is applied to the recorded
residuals. A bias is *detected* at a threshold when the recall over its tampered messages
(pooled over the environments) is >= 0.5 (the paper does not define "successfully captured";
this is our reading). The *subversion detectability index* is the smallest grid bias from
which every larger grid bias is detected; the *largest undetected bias* is the largest grid
bias that is not. The paper's *tolerable bias* (largest bias without perceptible impact) is
taken from Table VIII (0.04, 0.1, 5.0), not recomputed. The chosen threshold follows the
paper's rule: among thresholds whose index is below the tolerable bias for every class (both
bias shapes), the one with the fewest benign false positives.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.experiments.thresholds import (
    DETECTED_RECALL,
    TOLERABLE,
    attack,
    drive_s,
    paper_facts,
    pick_envs,
    record,
    score_at,
)
from raccon.onboard.bundle import load_bundle
from raccon.world.simulation import Scenario

BIASES = (0.0, 0.0001, 0.001, 0.01, 0.02, 0.03, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4,
          0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0)
KINDS = ("constant", "sinusoidal")
FREQS = ("continuous", "cluster", "discrete")
DEFAULT_THRESHOLDS = (0.25, 0.2, 0.18, 0.15, 0.13, 0.12)


def detectability(detected: dict[float, bool]) -> tuple[float | None, float | None]:
    """(index, largest undetected): smallest bias from which all larger are detected."""
    bs = sorted(detected)
    index = None
    for b in reversed(bs):
        if not detected[b]:
            break
        index = b
    undetected = [b for b in bs if not detected[b]]
    return index, (max(undetected) if undetected else None)


def run_subversion(ctx: ExperimentContext) -> ExperimentResult:
    bundle = load_bundle(ctx.model_dir)
    predictor = bundle.default_predictor
    m = bundle.persistence_steps
    paper = paper_facts(ctx).get("tables", {}).get("VIII", {})
    rows_order = paper.get("row_order") or [str(t) for t in DEFAULT_THRESHOLDS]
    thresholds = [float(t) for t in rows_order]
    cells = paper.get("cells", {})
    envs = pick_envs(ctx, 2)
    dur = drive_s(ctx)
    keys = [(f, k, b) for f in FREQS for k in KINDS for b in BIASES]
    # pooled confusion counts per (attack, threshold); benign FP per threshold
    tp = {(key, t): 0 for key in keys for t in thresholds}
    pos = {(key, t): 0 for key in keys for t in thresholds}
    fp_n = dict.fromkeys(thresholds, 0)
    neg_n = dict.fromkeys(thresholds, 0)
    for i, env in enumerate(envs):
        scen = [Scenario(env, None, ctx.seed)] + [Scenario(env, attack(*key), ctx.seed)
                                                  for key in keys]
        recs = record(bundle, scen, ctx.world, dur, predictor, ctx.workers)
        for t in thresholds:
            s = score_at(recs[0], t, m)
            fp_n[t] += s["fp"]
            neg_n[t] += s["n_negatives"]
            for key, rec in zip(keys, recs[1:], strict=True):
                s = score_at(rec, t, m)
                tp[(key, t)] += s["tp"]
                pos[(key, t)] += s["n_positives"]
        ctx.report((i + 1) / len(envs))
    rows: list[dict[str, Any]] = []
    for t in thresholds:
        row: dict[str, Any] = {"threshold": t,
                               "benign_fp_pct": 100.0 * fp_n[t] / max(1, neg_n[t])}
        ok = True
        for f in FREQS:
            for k in KINDS:
                det = {b: pos[((f, k, b), t)] > 0
                       and tp[((f, k, b), t)] / pos[((f, k, b), t)] >= DETECTED_RECALL
                       for b in BIASES}
                index, undetected = detectability(det)
                row[f"{f}_{k}_index"] = index
                row[f"{f}_{k}_largest_undetected"] = undetected
                ok &= index is not None and index < TOLERABLE[f]
        row["acceptable"] = ok
        pc = cells.get(next((r for r in rows_order if float(r) == t), ""), {})
        row["paper_benign_fp_pct"] = pc.get("false_positives_benign_pct")
        for f in FREQS:
            sdi = pc.get("subversion_detectability_index", {}).get(f, {})
            row[f"paper_{f}_constant_index"] = sdi.get("min_constant_bias")
            row[f"paper_{f}_sinusoidal_index"] = sdi.get("min_sinusoidal_bias_amplitude")
        row["paper_chosen"] = bool(pc.get("highlighted", False))
        rows.append(row)
    acceptable = [r for r in rows if r["acceptable"]]
    chosen = (min(acceptable, key=lambda r: (r["benign_fp_pct"], -r["threshold"]))["threshold"]
              if acceptable else None)
    for r in rows:
        r["chosen"] = r["threshold"] == chosen
    tol_rows = [{"frequency": f, "paper_tolerable_bias": TOLERABLE[f],
                 **{f"largest_undetected_at_{t:g}": r[f"{f}_constant_largest_undetected"]
                    for t, r in zip(thresholds, rows, strict=True)}} for f in FREQS]
    summary = (
        f"Open-loop detector subversion (detection only; one drive per bias, every threshold "
        f"applied to the recorded residuals) in {', '.join(e.name for e in envs)}, {dur:.0f} s "
        f"drives, predictor {predictor}, {len(BIASES)} bias values per shape. Detected = "
        f"pooled recall over tampered messages >= {DETECTED_RECALL:g} (our reading). Tolerable "
        f"biases are the paper's ({TOLERABLE}). Chosen threshold by the paper's rule: "
        f"{chosen if chosen is not None else 'none acceptable'} (paper: 0.15, Highway-Day-Windy)."
    )
    why = ("Different environments, predictor, attack timing and sinusoid frequency (the paper "
           "gives none); the paper's definition of detection is not stated.")
    return ExperimentResult(
        name="subversion", title="Detector subversion (paper section XI, Table VIII)",
        summary=summary,
        tables=[ResultTable("table-VIII", "Threshold and subversion detectability index",
                            rows, why),
                ResultTable("subversion-tolerance", "Largest undetected constant bias",
                            tol_rows, why)],
        extra={"chosen_threshold": chosen, "biases": list(BIASES),
               "envs": [e.name for e in envs],
               "median_benign_fp_pct": float(np.median([r["benign_fp_pct"] for r in rows]))})
