"""Paper section IX, "Anomaly Detection Threshold": detection metrics vs threshold, benign
false positives vs threshold, and the paper's three-stage per-environment threshold selection.

**Open loop.** The Comparator's residual ``|a_E^C - a_E^pred|`` does not depend on the
threshold, but a closed-loop drive does (mitigation changes the trajectory, hence the
following residuals). To score many thresholds on the same drives, every drive here is made
with a copy of the bundle whose thresholds are ``1e9`` (the detector never flags, the ego
drives plain CACC), the residual is recorded per control step, and each threshold is applied
afterwards with the Comparator's rule (``m = persistence_steps`` consecutive steps above the
threshold, suppressed while there is no fresh V2V message), then scored per message with
:func:`raccon.evaluation.scoring.score_messages`. This measures detection only, not
mitigation.

**Attack.** The paper evaluates a "clustered sinusoidal attack corrupting about 25% of the
V2V messages" without giving its parameters (``facts.threshold_study`` has none), so we use a
falsification of the reported acceleration by ``1.0*sin(0.5 t)`` during 5 s every 20 s
(25% of the messages after the start).

**Three-stage selection** (section IX; our reading, per environment, on the 0.05 grid and
then on a 0.01 grid):

1. *acceptable range under attack*: the thresholds of the 0.05 grid whose F1 is within
   ``F1_TOL`` of the environment's best F1 and whose recall is within ``RECALL_TOL`` of its
   best recall (recall is prioritised); the range is their span ``[lo, hi]``;
2. *benign overhead*: on a 0.01 grid inside ``[lo, hi]``, drop the thresholds whose benign
   message false-positive rate is >= 30% (the paper's cap); the refined range starts at the
   smallest remaining one (the paper's 0.1-0.25 -> 0.13-0.25);
3. *detector subversion*: within the refined range, keep the thresholds at which constant and
   sinusoidal biases at 1x, 2x and 4x the paper's tolerable bias (Table VIII: continuous
   0.04, cluster 0.1, discrete 5.0) are all detected (recall over tampered messages >= 0.5),
   and choose the one with the fewest benign false positives (the largest). If none
   qualifies, the smallest threshold of the refined range is chosen (the most sensitive one
   the FP cap allows) and the row says so.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from raccon.attacks.spec import AttackSpec, Bias
from raccon.evaluation.scoring import score_messages
from raccon.experiments.base import ExperimentContext, ExperimentResult, ResultTable
from raccon.onboard.bundle import ModelBundle, load_bundle, save_bundle
from raccon.onboard.strategy import RacconStrategy
from raccon.training.thresholds import persistent_residual
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS, Environment
from raccon.world.executor import Shards, shards
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import StrategyContext

GRID = tuple(round(0.05 * i, 2) for i in range(1, 11))  # 0.05 .. 0.50
FINE_STEP = 0.01
FP_CAP_PCT = 30.0
F1_TOL = 0.1
RECALL_TOL = 0.15
DETECTED_RECALL = 0.5
ATTACK_START_S = 15.0
CLUSTER_PERIOD_S = 20.0
CLUSTER_DURATION_S = 5.0
DISCRETE_PERIOD_S = 2.0
SIN_F = 0.5
STUDY_AMPLITUDE = 1.0
#: the paper's tolerable bias per attack frequency (Table VIII headers)
TOLERABLE = {"continuous": 0.04, "cluster": 0.1, "discrete": 5.0}
NEVER = 1e9
METHOD = "paper-three-stage"


# ------------------------------------------------------------------ open-loop recording
class ResidualRecorder(RacconStrategy):
    """RacconStrategy that also records the Comparator's residual per control step."""

    def start(self, context: StrategyContext) -> None:
        super().start(context)
        self.resid_ = np.zeros((context.n_steps, self.ego_rows_.shape[0]))

    def act(self, obs: np.ndarray) -> np.ndarray:
        k = self.k_
        cmd = super().act(obs)
        if k < self.resid_.shape[0]:
            self.resid_[k] = self.runtime.residual_[self.ego_rows_]
        return cmd

    def finish(self) -> dict[str, Any]:
        res = super().finish()
        res["steps"]["residual"] = self.resid_[: self.k_]
        return res


def open_loop_bundle(bundle: ModelBundle) -> ModelBundle:
    """A copy of ``bundle`` (in memory) whose detector never flags (its thresholds fixed)."""
    table = {e: NEVER for e in ENVIRONMENTS}
    thresholds = bundle.meta.thresholds.model_copy(
        update={"per_env": {"paper": dict(table), "trusted": dict(table)}, "adaptive": None})
    return replace(bundle, meta=bundle.meta.model_copy(update={"thresholds": thresholds}))


def record(bundle: ModelBundle, scenarios: Sequence[Scenario], world: WorldConfig,
           duration_s: float, predictor: str | None = None, workers: int | Shards = 1
           ) -> list[dict[str, np.ndarray]]:
    """Drive ``scenarios`` open loop; per scenario the residual, held seq, no_comm, log,
    split over ``workers``. What a record scores does not depend on the split; its length
    may: a shard stops when all its rows have collided, and after a row's own end its
    record holds no message (``held_seq`` -1)."""
    with shards(workers) as pool:
        return pool.map(_record, list(scenarios), open_loop_bundle(bundle), world,
                        duration_s, predictor)


def _record(scenarios: list[Scenario], bundle: ModelBundle, world: WorldConfig,
            duration_s: float, predictor: str | None) -> list[dict[str, np.ndarray]]:
    strat = ResidualRecorder(bundle, predictor)
    res = simulate(scenarios, strat, world, duration_s, log_messages=True)
    steps = res.strategy_results["steps"]
    return [{"residual": steps["residual"][:, b], "held_seq": steps["held_seq"][:, b],
             "no_comm": steps["no_comm"][:, b], "log": res.message_log(b)}
            for b in range(len(scenarios))]


def flags_at(rec: dict[str, np.ndarray], thr: float, persistence: int) -> np.ndarray:
    """The Comparator's flags at ``thr`` on a recorded residual (as on board)."""
    return (persistent_residual(rec["residual"], persistence) > thr) & ~rec["no_comm"]


def score_at(rec: dict[str, np.ndarray], thr: float, persistence: int) -> dict[str, Any]:
    return score_messages(rec["log"], rec["held_seq"], flags_at(rec, thr, persistence))


# ------------------------------------------------------------------ attacks
def attack(frequency: str, kind: str, b: float) -> AttackSpec:
    """A falsification of the reported acceleration: constant ``b`` or ``b*sin(0.5 t)``."""
    bias = Bias(kind="constant", b=b) if kind == "constant" else Bias(kind="sinusoidal", b=b,
                                                                          f=SIN_F)
    timing: dict[str, Any] = {}
    if frequency == "cluster":
        timing = {"period_s": CLUSTER_PERIOD_S, "duration_s": CLUSTER_DURATION_S}
    elif frequency == "discrete":
        timing = {"period_s": DISCRETE_PERIOD_S}
    return AttackSpec(name=f"{frequency} {kind} {b:g}", operation="mutation",
                      frequency=frequency, impact="collision", bias=bias,
                      start_s=ATTACK_START_S, mechanism="falsification",
                      **timing)


def drive_s(ctx: ExperimentContext) -> float:
    return 60.0 * (min(ctx.minutes, 1.5) if ctx.quick else ctx.minutes)


def pick_envs(ctx: ExperimentContext, quick_n: int) -> list[Environment]:
    return list(ctx.envs[:quick_n]) if ctx.quick else list(ctx.envs)


def paper_facts(ctx: ExperimentContext) -> dict[str, Any]:
    from raccon.evaluation.evaluate import paper_tables_path

    path = ctx.paper_tables or paper_tables_path()
    try:
        return dict(json.loads(Path(path).read_text()))
    except (OSError, ValueError):
        return {}


def subversion_ok(recs: dict[tuple[str, str, float], dict[str, np.ndarray]], thr: float,
                  persistence: int) -> bool:
    """Every recorded subversion attack (keys: frequency, kind, bias) detected at ``thr``."""
    for rec in recs.values():
        r = score_at(rec, thr, persistence)["recall"]
        if r is None or r < DETECTED_RECALL:
            return False
    return True


def _fine(lo: float, hi: float) -> list[float]:
    n = int(round((hi - lo) / FINE_STEP))
    return [round(lo + FINE_STEP * i, 2) for i in range(n + 1)]


def _med(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.median(v)) if v else None


def three_stage(metrics: dict[float, dict[str, Any]], benign: dict[str, np.ndarray],
                subv: dict[tuple[str, str, float], dict[str, np.ndarray]],
                persistence: int) -> dict[str, Any]:
    """The paper's three-stage selection for one environment (see the module docstring)."""
    f1 = {t: (m["f1"] or 0.0) for t, m in metrics.items()}
    rc = {t: (m["recall"] or 0.0) for t, m in metrics.items()}
    best_f1, best_rc = max(f1.values()), max(rc.values())
    stage1 = [t for t in GRID if f1[t] >= best_f1 - F1_TOL and rc[t] >= best_rc - RECALL_TOL]
    if not stage1:
        stage1 = [t for t in GRID if f1[t] >= best_f1 - F1_TOL]
    lo, hi = min(stage1), max(stage1)
    fine = _fine(lo, hi)
    fp = {t: score_at(benign, t, persistence)["false_positive_pct"] or 0.0 for t in fine}
    stage2 = [t for t in fine if fp[t] < FP_CAP_PCT]
    note = ""
    if not stage2:  # even the top of the range breaks the cap: go above it on the fine grid
        up = _fine(hi, GRID[-1])
        stage2 = [t for t in up if (score_at(benign, t, persistence)["false_positive_pct"]
                                    or 0.0) < FP_CAP_PCT][:1] or [GRID[-1]]
        hi = stage2[0]
        note = "FP cap unmet inside the range; raised to the first threshold meeting it. "
    lo2 = min(stage2)
    fine2 = _fine(lo2, hi)
    ok = [t for t in fine2 if subversion_ok(subv, t, persistence)]
    if ok:
        chosen = max(ok)  # fewest benign false positives among the acceptable ones
    else:
        chosen = lo2
        note += "no threshold of the refined range detects the tolerable biases; took its low end."
    fp_c = score_at(benign, chosen, persistence)["false_positive_pct"]
    return {"stage1_range": [lo, hi], "stage2_range": [lo2, hi], "stage3_ok": ok,
            "threshold": chosen, "benign_fp_pct": fp_c, "note": note.strip()}


def write_bundle(src: Path, dst: Path, predictor: str, table: dict[str, float],
                 selection: dict[str, Any]) -> Path:
    """A new bundle at ``dst``: ``src``'s models, ``predictor``'s thresholds from ``table``
    (fixed: they were chosen on fixed comparisons)."""
    orig = load_bundle(src)
    meta = orig.meta.model_dump()  # a plain copy; save_bundle validates the result
    thr = meta["thresholds"]
    old_method = thr["method"]
    per_env = dict(thr["per_env"][predictor])
    per_env.update({e: float(v) for e, v in table.items()})
    thr["per_env"][predictor] = per_env
    # chosen in open loop on fixed comparisons: the new table is a fixed one
    adaptive = {p: a for p, a in (thr.get("adaptive") or {}).items() if p != predictor}
    thr["adaptive"] = adaptive or None
    thr["method"] = METHOD
    thr["methods_per_predictor"] = {p: (METHOD if p == predictor else old_method)
                                    for p in thr["per_env"]}
    thr["paper_three_stage"] = {"predictor": predictor, "source_bundle": orig.version,
                                "source_method": old_method, "envs": sorted(table),
                                "kept_from_source": sorted(set(per_env) - set(table)),
                                "fp_cap_pct": FP_CAP_PCT, "selection": selection}
    meta["model_version"] = f"{orig.version}+paper-thr"
    if dst.exists():
        shutil.rmtree(dst)
    return save_bundle(dst, meta, dict(orig.models))


# ------------------------------------------------------------------ experiment
def _boxplots(per_env: dict[str, dict[float, dict[str, Any]]],
              benign_fp: dict[str, dict[float, float]], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    labels = [f"{t:.2f}" for t in GRID]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, key in zip(axes, ("recall", "precision", "f1"), strict=True):
        data = [[m[t][key] for m in per_env.values() if m[t][key] is not None] or [np.nan]
                for t in GRID]
        ax.boxplot(data, tick_labels=labels)
        ax.set_title(f"{key} (clustered sinusoidal attack, open loop)")
        ax.set_xlabel("anomaly threshold (m/s^2)")
        ax.set_ylim(-0.02, 1.02)
        ax.tick_params(axis="x", rotation=60)
    fig.tight_layout()
    p1 = out_dir / "thresholds-detection.png"
    fig.savefig(p1, dpi=100)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.boxplot([[fp[t] for fp in benign_fp.values()] for t in GRID], tick_labels=labels)
    ax.set_title("benign false positives")
    ax.set_xlabel("anomaly threshold (m/s^2)")
    ax.set_ylabel("false positive messages (%)")
    ax.tick_params(axis="x", rotation=60)
    fig.tight_layout()
    p2 = out_dir / "thresholds-benign-fp.png"
    fig.savefig(p2, dpi=100)
    plt.close(fig)
    return [p1, p2]


def _paper_cells(t: float, facts: dict[str, Any]) -> dict[str, Any]:
    def inside(r: list[float] | None) -> bool:
        return r is not None and r[0] - 1e-9 <= t <= r[1] + 1e-9

    br = facts.get("best_recall", {})
    f1o = facts.get("f1_optimum", {})
    return {
        "paper_recall": (f"~{br.get('recall_approx')}" if inside(br.get("threshold_range"))
                         else ("degrading" if inside(
                             facts.get("recall_degrades_as_threshold_increases_over"))
                             else None)),
        "paper_precision": ("-".join(map(str, facts["precision_at_best_recall_range"]))
                            if inside(br.get("threshold_range"))
                            and "precision_at_best_recall_range" in facts else None),
        "paper_f1": (f"~{f1o.get('f1_approx')} (optimum)" if inside(f1o.get("threshold_range"))
                     else None),
    }


def run_thresholds(ctx: ExperimentContext) -> ExperimentResult:
    bundle = load_bundle(ctx.model_dir)
    predictor = bundle.default_predictor
    m = bundle.persistence_steps
    envs = pick_envs(ctx, 3)
    dur = drive_s(ctx)
    study = attack("cluster", "sinusoidal", STUDY_AMPLITUDE)
    subv_specs = {(f, k, TOLERABLE[f] * x): attack(f, k, TOLERABLE[f] * x)
                  for f in TOLERABLE for k in ("constant", "sinusoidal") for x in (1, 2, 4)}
    per_env: dict[str, dict[float, dict[str, Any]]] = {}
    benign_fp: dict[str, dict[float, float]] = {}
    tampered_pct: dict[str, float] = {}
    chosen: dict[str, dict[str, Any]] = {}
    for i, env in enumerate(envs):
        scen = [Scenario(env, study, ctx.seed), Scenario(env, None, ctx.seed)]
        scen += [Scenario(env, a, ctx.seed) for a in subv_specs.values()]
        recs = record(bundle, scen, ctx.world, dur, predictor, ctx.workers)
        att, ben = recs[0], recs[1]
        subv = dict(zip(subv_specs, recs[2:], strict=True))
        per_env[env.name] = {t: score_at(att, t, m) for t in GRID}
        benign_fp[env.name] = {t: float(score_at(ben, t, m)["false_positive_pct"] or 0.0)
                               for t in GRID}
        s0 = per_env[env.name][GRID[0]]
        tampered_pct[env.name] = 100.0 * s0["n_positives"] / max(1, s0["n_messages"])
        chosen[env.name] = three_stage(per_env[env.name], ben, subv, m)
        ctx.report((i + 1) / len(envs))
    figs = _boxplots(per_env, benign_fp, ctx.out_dir)
    facts = paper_facts(ctx).get("facts", {}).get("threshold_study", {})
    rows = []
    for t in GRID:
        rows.append({"threshold": t,
                     "recall_median": _med([per_env[e][t]["recall"] for e in per_env]),
                     "precision_median": _med([per_env[e][t]["precision"] for e in per_env]),
                     "f1_median": _med([per_env[e][t]["f1"] for e in per_env]),
                     "benign_fp_pct_median": _med([benign_fp[e][t] for e in benign_fp]),
                     **_paper_cells(t, facts)})
    hdw = facts.get("highway_day_windy", {})
    sel_rows = []
    for e, c in chosen.items():
        paper = hdw if e.lower() == str(hdw.get("environment", "")).lower() else {}
        sel_rows.append({"env": e, "stage1_range": c["stage1_range"],
                         "stage2_range": c["stage2_range"], "threshold": c["threshold"],
                         "benign_fp_pct": c["benign_fp_pct"],
                         "subversion_criterion_met": bool(c["stage3_ok"]), "note": c["note"],
                         "paper_stage1_range": paper.get("ballpark_threshold_range"),
                         "paper_stage2_range": paper.get("refined_threshold_range"),
                         "paper_threshold": paper.get("chosen_threshold")})
    table = {e: float(c["threshold"]) for e, c in chosen.items()}
    new = write_bundle(Path(ctx.model_dir), ctx.out_dir / "bundle-paper-thresholds", predictor,
                       table, {e: {k: v for k, v in c.items() if k != "stage3_ok"}
                               for e, c in chosen.items()})
    why = ("Ours: open-loop detection on short drives of few environments with our attack "
           "parameters and our predictor; the paper gives only ranges, for 24 environments.")
    summary = (
        f"Open-loop threshold sweep (detection only: each drive is made once with a detector "
        f"that never mitigates and every threshold is applied to its recorded residuals, since "
        f"in closed loop mitigation would change the residuals) over {len(envs)} environments, "
        f"{dur:.0f} s drives, predictor {predictor}, persistence {m}. Attack: falsified "
        f"acceleration {STUDY_AMPLITUDE:g}*sin({SIN_F:g} t), {CLUSTER_DURATION_S:g} s every "
        f"{CLUSTER_PERIOD_S:g} s (our choice; the paper gives no parameters), "
        f"{np.mean(list(tampered_pct.values())):.1f}% of scored messages tampered. "
        f"Three-stage selection chose {table}; new bundle {new.name} "
        f"({load_bundle(new).version}).")
    return ExperimentResult(
        name="thresholds", title="Anomaly detection threshold (paper section IX)",
        summary=summary,
        tables=[ResultTable("thresholds-sweep", "Median detection metrics vs threshold",
                            rows, why),
                ResultTable("thresholds-selection", "Three-stage per-environment threshold",
                            sel_rows, why)],
        figures=figs,
        extra={"bundle": str(new), "per_env": {e: {str(t): v for t, v in d.items()}
                                               for e, d in per_env.items()},
               "benign_fp_pct": {e: {str(t): v for t, v in d.items()}
                                 for e, d in benign_fp.items()},
               "tampered_pct": tampered_pct, "thresholds": table})
