"""Campaigns: every attack of a campaign (plus a benign run) in each environment and seed.

:func:`run_campaign` is what ``raccon simulate`` calls. It batches the scenarios, runs them
through the engine, summarises each run from the online counters, classifies its severity
against the benign run of the same environment and seed, and (optionally) writes a Parquet
trace and plots per run. Scenarios run in batches of bounded size, so a large campaign never
holds more than one batch of traces in memory.

Physically impossible lead traces. A recorded lead trace replayed in an environment whose road
cannot deliver its braking (its smoothed peak deceleration exceeds
:attr:`~raccon.world.environments.Environment.d_max_mps2`, for example a dry-road trace in
``highway-day-rainy``) makes every strategy collide, benign runs included. :func:`run_campaign`
then emits a :class:`PhysicsWarning` and records each such (trace, environment) pair in the
results' top-level ``physics_warnings`` list (and ``lead_exceeds_d_max`` on every run); see
:func:`check_lead_physics`.
"""

from __future__ import annotations

import json
import math
import re
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple, Protocol

import numpy as np

from raccon.attacks.spec import AttackSpec, Campaign, CampaignError
from raccon.evaluation.runs_dataset import RunsWriter, jsonable
from raccon.metrics.summary import severity, summarize
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import Environment
from raccon.world.executor import Shards, shards, worker_count
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import BatchResult, Scenario, simulate
from raccon.world.strategies import Strategy, make_strategy

ProgressFn = Callable[[float], None]

PEAK_DECEL_SMOOTHING_S = 0.5
"""Width (s) of the centred running median taken before a trace's peak deceleration: a spike
shorter than half of it (a noisy sample of NGSIM's acceleration or of a differenced speed)
does not count as braking, while braking held that long passes unchanged."""

D_MAX_TOLERANCE_MPS2 = 0.05
"""Margin (m/s^2) above ``d_max_mps2`` for rounding and resampling before a trace is flagged."""


class PhysicsWarning(UserWarning):
    """A lead trace brakes harder than the road of an environment allows (``d_max_mps2``):
    the ego cannot match it, and even benign runs may collide."""


class PeakDeceleration(NamedTuple):
    """A trace's hardest braking: how hard (m/s^2, >= 0), when, and which signal shows it."""

    decel_mps2: float
    at_s: float
    basis: Literal["speed", "acceleration", "none"]


def peak_deceleration(lead: Any, duration_s: float | None = None,
                      smoothing_s: float = PEAK_DECEL_SMOOTHING_S) -> PeakDeceleration:
    """The peak deceleration (m/s^2), its time (s) and basis, over the first ``duration_s``.

    ``lead`` needs ``dt_s`` and ``speed_mps``; ``accel_mps2`` is used when present (and not
    ``None``). The deceleration is the larger of the recorded acceleration's and the speed
    derivative's (central differences), each after a centred running median over
    ``smoothing_s`` (isolated noisy samples drop out, sustained braking stays): the speed is
    what moves the lead (its position integrates the speed), so a recorded acceleration that
    understates the braking does not hide it (NGSIM's recorded acceleration is clipped at
    3.41 m/s^2 where its speed drops faster). ``basis`` says which signal gave the peak.
    Non-finite samples are ignored. ``(0.0, 0.0, "none")`` when the trace never brakes.
    """
    dt = float(lead.dt_s)
    speed = np.asarray(lead.speed_mps, dtype=float).ravel()
    n = speed.size
    if duration_s is not None:
        n = min(n, int(math.floor(duration_s / dt + 1e-9)) + 1)
    window = max(1, int(round(smoothing_s / dt)))
    series: list[tuple[Literal["speed", "acceleration"], np.ndarray]] = []
    if n >= 2:
        series.append(("speed", np.gradient(speed[:n], dt)))
    accel = getattr(lead, "accel_mps2", None)
    if accel is not None:
        series.append(("acceleration", np.asarray(accel, dtype=float).ravel()[:n]))
    best = PeakDeceleration(0.0, 0.0, "none")
    for basis, x in series:
        if not np.isfinite(x).any():
            continue
        smooth = running_median(x, window)
        smooth = np.where(np.isfinite(smooth), smooth, np.inf)
        # the first and last window // 2 samples repeat the nearest full window's median: say
        # when that window's centre is, not the trace's first (or last) sample
        lo = (window | 1) // 2 if x.size > (window | 1) else 0
        k = lo + int(np.argmin(smooth[lo:x.size - lo]))
        if -smooth[k] > best.decel_mps2:
            best = PeakDeceleration(float(-smooth[k]), k * dt, basis)
    return best


def running_median(x: np.ndarray, window: int, chunk: int = 65536) -> np.ndarray:
    """Centred running median over ``window`` samples (forced odd), same length as ``x``;
    NaN samples are ignored (all-NaN windows give NaN).

    Only full windows are taken: the first and last ``window // 2`` samples repeat the median
    of the nearest full window. Padding the series instead (repeating its end values, or
    shrinking the window) lets the end samples outvote the rest, so a single glitch in the
    first or last sample would pass as sustained braking (speed 11, 10, 10, ... m/s at 10 Hz
    differentiates to -10 m/s^2 at t = 0). A series shorter than ``window`` is one window: its
    median, everywhere.
    """
    x = np.asarray(x, dtype=float)
    window = max(1, int(window)) | 1
    if window == 1 or x.size < 2:
        return x.copy()
    median = np.nanmedian if not np.isfinite(x).all() else np.median
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows
        if x.size <= window:
            return np.full(x.size, float(median(x)))
        half = window // 2
        view = np.lib.stride_tricks.sliding_window_view(x, window)  # x.size - 2 half windows
        full = np.empty(view.shape[0])
        for i in range(0, view.shape[0], chunk):
            full[i:i + chunk] = median(view[i:i + chunk], axis=1)
    return np.concatenate((np.full(half, full[0]), full, np.full(half, full[-1])))


def check_lead_physics(lead: LeaderTrajectory | None, envs: Sequence[Environment],
                       duration_s: float | None = None, *, warn: bool = True,
                       stacklevel: int = 2) -> list[dict[str, Any]]:
    """The environments whose road cannot deliver the braking of ``lead``.

    One record per flagged environment: ``{"trace", "env", "peak_decel_mps2", "d_max_mps2",
    "at_s", "basis"}`` (the trace's ``source``, the environment's name, the smoothed peak
    deceleration over the first ``duration_s``, the road's limit, when the peak happens and
    whether the speed or the recorded acceleration shows it; see :func:`peak_deceleration`).
    A trace is flagged where its peak exceeds ``d_max_mps2 + D_MAX_TOLERANCE_MPS2``. With
    ``warn`` (and any record) one :class:`PhysicsWarning` names them all.
    """
    if lead is None:
        return []
    peak, at, basis = peak_deceleration(lead, duration_s)
    trace = str(getattr(lead, "source", "lead trace"))
    records = [{"trace": trace, "env": env.name, "peak_decel_mps2": round(peak, 3),
                "d_max_mps2": round(env.d_max_mps2, 3), "at_s": round(at, 2), "basis": basis}
               for env in envs if peak > env.d_max_mps2 + D_MAX_TOLERANCE_MPS2]
    if warn and records:
        limits = ", ".join(f"{r['env']} (d_max {r['d_max_mps2']:.2f})" for r in records)
        warnings.warn(
            f"lead trace {trace!r} brakes at {peak:.2f} m/s^2 (t = {at:.1f} s), harder than "
            f"the road allows in {len(records)} environment(s): {limits} m/s^2; the ego "
            "cannot match it, so even benign runs may collide",
            PhysicsWarning, stacklevel=stacklevel + 1)
    return records


#: a recorded leader whose reported acceleration has the opposite sign of its speed's change
#: this often (% of the time it accelerates or brakes beyond REPORT_MIN_ACCEL_MPS2, both
#: averaged over REPORT_WINDOW_S) reports what it does not do: a faulty sender
REPORT_OPPOSITE_PCT = 5.0
REPORT_MIN_ACCEL_MPS2 = 0.5
REPORT_WINDOW_S = 1.0


def check_lead_reports(lead: LeaderTrajectory | None, duration_s: float | None = None
                       ) -> dict[str, Any] | None:
    """Does a recorded leader's acceleration, the value its V2V messages report, agree with
    its motion? ``None`` when it does (or there is no recorded acceleration); otherwise
    ``{"trace", "opposite_sign_pct", "rms_mps2"}``: the share of the time (its speed's
    change beyond :data:`REPORT_MIN_ACCEL_MPS2`) the two have opposite signs, above
    :data:`REPORT_OPPOSITE_PCT`, and their RMS difference, both over
    :data:`REPORT_WINDOW_S` averages of the first ``duration_s``. Flags behind such a
    leader are not all false: its messages do contradict what the radar sees (CARMA run 13's
    leader and follower 1 report braking while they speed up, and the reverse, at low
    speed)."""
    accel = None if lead is None else getattr(lead, "accel_mps2", None)
    if lead is None or accel is None:
        return None
    dt = float(lead.dt_s)
    speed = np.asarray(lead.speed_mps, dtype=float).ravel()
    n = speed.size if duration_s is None else min(speed.size,
                                                  int(math.floor(duration_s / dt)) + 1)
    k = max(1, int(round(REPORT_WINDOW_S / dt)))
    if n < k + 2:
        return None
    box = np.ones(k) / k
    reported = np.convolve(np.asarray(accel, float).ravel()[:n], box, "valid")
    moved = np.convolve(np.gradient(speed[:n], dt), box, "valid")
    ok = np.isfinite(reported) & np.isfinite(moved)
    big = ok & (np.abs(moved) > REPORT_MIN_ACCEL_MPS2)
    if not big.any():
        return None
    opposite = 100.0 * float(np.mean(np.sign(reported[big]) != np.sign(moved[big])))
    if opposite <= REPORT_OPPOSITE_PCT:
        return None
    rms = float(np.sqrt(np.mean((reported[ok] - moved[ok]) ** 2)))
    return {"trace": str(getattr(lead, "source", "lead trace")),
            "opposite_sign_pct": round(opposite, 1), "rms_mps2": round(rms, 3)}


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.+-]+", "_", name)[:120]


def run_file_stem(env: str, attack: str, strategy: str, seed: int) -> str:
    return f"{_safe(env)}__{_safe(attack)}__{_safe(strategy)}__s{seed}"


def build_scenarios(campaign: Campaign | None, envs: Sequence[Environment],
                    seeds: Sequence[int], lead: LeaderTrajectory | None = None,
                    include_benign: bool = True) -> list[Scenario]:
    attacks: list[AttackSpec | None] = [None] if include_benign else []
    if campaign is not None:
        attacks.extend(campaign.attacks)
    return [Scenario(env, a, seed, lead) for env in envs for seed in seeds for a in attacks]


def summarize_batch(res: BatchResult) -> list[dict[str, Any]]:
    world = res.world
    runs = []
    for b, sc in enumerate(res.scenarios):
        run: dict[str, Any] = {
            "attack": sc.attack_name,
            "strategy": res.strategy,
            "env": sc.env.name,
            "seed": sc.seed,
            "lead": sc.lead.source if sc.lead is not None else "generator",
        }
        if sc.attack is not None:
            run["operation"] = sc.attack.operation
            run["frequency"] = sc.attack.frequency
            run["mechanism"] = sc.attack.mechanism.kind
            run["impact"] = sc.attack.derived_impact
            run["bias"] = sc.attack.bias.kind if sc.attack.bias is not None else None
            if sc.attack.combine is not None:
                part = sc.attack.combine
                run["combine"] = {"operation": part.operation, "mechanism": part.mechanism.kind,
                                  "bias": part.bias.kind if part.bias is not None else None}
        run.update(summarize(res.metrics[b], res.string[b], world.dt_s, world.platoon_size,
                             world.ego))
        extra = res.strategy_results.get("runs")
        if extra is not None:
            run.update(extra[b])
        runs.append(run)
    return runs


def add_severity(runs: list[dict[str, Any]],
                 benign: dict[tuple[Any, ...], dict[str, Any]] | None = None) -> None:
    """Each run's ``severity`` against the benign run of its environment, seed, strategy and
    leader: among ``runs``, or in ``benign`` (by :func:`benign_key`) when given."""
    if benign is None:
        benign = {benign_key(r): r for r in runs if r["attack"] == "benign"}
    for r in runs:
        ref = benign.get(benign_key(r))
        r["severity"] = severity(r, r if r["attack"] == "benign" else ref)


def benign_key(run: dict[str, Any]) -> tuple[Any, ...]:
    """What pairs a run with its benign reference: environment, seed, strategy, leader."""
    return (run["env"], run["seed"], run["strategy"], run["lead"])


RUNS_IN_JSON = 10_000
"""``results.json`` lists every run of a campaign of up to this many; a larger one's runs are
in the Parquet dataset only (``runs/``, :mod:`raccon.evaluation.runs_dataset`), and the
result holds ``groups`` (:class:`AttackGroups`), so memory grows by a few numbers per run,
not by the runs."""


class AttackGroups:
    """Per attack and strategy, over the runs added: environments, runs, collisions, the
    lowest THW, mean time below 0.55 s and above 0.75 s, severe runs (``raccon simulate``'s
    table for several environments), added up batch by batch. The rows come in the order of
    each group's first run in the campaign and the means are exactly rounded sums
    (``math.fsum``), so they are the same whatever order the batches complete in."""

    def __init__(self) -> None:
        self._g: dict[tuple[str, str], dict[str, Any]] = {}

    def add(self, runs: Sequence[dict[str, Any]], indices: Sequence[int]) -> None:
        """``runs``, the campaign's runs ``indices``."""
        for i, r in zip(indices, runs, strict=True):
            g = self._g.setdefault((r["attack"], r["strategy"]), {
                "first": i, "envs": set(), "runs": 0, "collisions": 0, "thw_min_s": None,
                "below": [], "above": [], "severe": 0})
            g["first"] = min(g["first"], i)
            g["envs"].add(r["env"])
            g["runs"] += 1
            g["collisions"] += bool(r["collision"])
            g["severe"] += r.get("severity") == "severe"
            thw = r["thw"]
            if thw["min_s"] is not None:
                g["thw_min_s"] = (thw["min_s"] if g["thw_min_s"] is None
                                  else min(g["thw_min_s"], thw["min_s"]))
            for key, col in (("below", "below_pct"), ("above", "above_pct")):
                if thw[col] is not None:
                    g[key].append(thw[col])

    def rows(self) -> list[dict[str, Any]]:
        def mean(xs: list[float]) -> float | None:
            return math.fsum(xs) / len(xs) if xs else None

        return [{"attack": attack, "strategy": strategy, "envs": len(g["envs"]),
                 "runs": g["runs"], "collisions": g["collisions"], "thw_min_s": g["thw_min_s"],
                 "mean_below_0.55_pct": mean(g["below"]),
                 "mean_above_0.75_pct": mean(g["above"]), "severe": g["severe"]}
                for (attack, strategy), g in sorted(self._g.items(),
                                                    key=lambda kv: kv[1]["first"])]


def run_campaign(
    campaign: Campaign | None,
    envs: Sequence[Environment],
    strategy: str | Callable[[], Strategy] = "naive_cacc",
    *,
    seeds: Sequence[int] = (0,),
    world: WorldConfig | None = None,
    duration_s: float = 900.0,
    lead: LeaderTrajectory | None = None,
    out_dir: Path | None = None,
    traces: bool = True,
    batch_size: int | None = None,
    progress: ProgressFn | None = None,
    workers: int | Shards = 1,
    driver: Driver | None = None,
) -> dict[str, Any]:
    """Run the campaign and return ``{"runs": [...], "groups": [...], ...}``; write files
    when ``out_dir``: ``results.json``, the runs as a Parquet dataset (``runs/``, written as
    the batches complete, see :mod:`raccon.evaluation.runs_dataset`) and, with ``traces``,
    each run's trace and plot. A campaign of more than :data:`RUNS_IN_JSON` runs keeps no
    runs in memory: ``result["runs"]`` is None, ``result["groups"]`` sums them up by attack
    and strategy, and the dataset holds them all.

    ``result["physics_warnings"]`` lists the environments whose road cannot deliver the
    braking of ``lead`` (see :func:`check_lead_physics`; a :class:`PhysicsWarning` is emitted
    too), and every run has ``lead_exceeds_d_max``. Both are empty/False without ``lead``.

    With ``workers`` above 1 the batches run in that many processes (``strategy`` must then
    be a name or a picklable factory, a :class:`~raccon.world.strategies.StrategySpec`); a
    scenario drives the same in any batch, so the runs are the same, bit for bit. A
    :class:`~raccon.world.executor.Shards` given (local or Ray) is used and left open.

    ``driver`` drives each run instead of :func:`~raccon.world.simulation.simulate` (one run
    a batch: ``raccon sumo``'s co-simulation, :class:`~raccon.sumo.cosim.SumoScenario`); what
    it adds to a run (``sumo``) is in the run's summary.
    """
    world = world or WorldConfig()
    n_workers = worker_count(workers)
    if campaign is not None and (campaign.worlds or campaign.leads):
        raise CampaignError("this campaign lists 'worlds' or 'leads', which raccon evaluate "
                            "drives (raccon simulate drives one world and one leader: use "
                            "--lag-s and --lead-trace, or drop those keys)")
    physics = check_lead_physics(lead, envs, duration_s, stacklevel=2)
    reports = [w for w in [check_lead_reports(lead, duration_s)] if w is not None]
    flagged = {r["env"] for r in physics}
    scenarios = build_scenarios(campaign, envs, seeds, lead)
    total = len(scenarios)
    if driver is not None:
        batch_size = 1
    elif batch_size is None:
        batch_size = 24 if traces else 512
        if n_workers > 1:  # at least one batch per worker
            batch_size = max(1, min(batch_size, math.ceil(total / n_workers)))
    if out_dir is not None:
        # absolute: the workers write the traces, and a Ray worker's directory is its own
        out_dir = out_dir.resolve()
        out_dir.mkdir(parents=True, exist_ok=True)
    # the benign runs' batches first: every attacked run's severity is judged against one of
    # them, so an attacked batch that completes before the last benign one waits for it
    benign_idx = [i for i, sc in enumerate(scenarios) if sc.attack is None]
    attack_idx = [i for i, sc in enumerate(scenarios) if sc.attack is not None]
    batches = [idx[s:s + batch_size] for idx in (benign_idx, attack_idx)
               for s in range(0, len(idx), batch_size)]
    n_benign = math.ceil(len(benign_idx) / batch_size)
    specs = {id(a): json.dumps(a.model_dump(mode="json")) for a in
             (campaign.attacks if campaign is not None else [])}
    job: _Job = (strategy, world, duration_s, traces and out_dir is not None, out_dir,
                 flagged, driver)
    keep = total <= RUNS_IN_JSON
    kept: dict[int, dict[str, Any]] = {}
    benign: dict[tuple[Any, ...], dict[str, Any]] = {}
    groups = AttackGroups()
    writer = RunsWriter(out_dir) if out_dir is not None else None

    def take(k: int, batch_runs: list[dict[str, Any]]) -> None:
        idx = batches[k]
        for r in batch_runs:  # the leader's messages contradict its motion (see reports)
            r["lead_reports_inconsistent"] = bool(reports)
        add_severity(batch_runs, None if k < n_benign else benign)
        groups.add(batch_runs, idx)
        if writer is not None:
            writer.write(k, batch_runs, idx, [specs.get(id(scenarios[i].attack))
                                              if scenarios[i].attack is not None else None
                                              for i in idx])
        if keep:
            kept.update(zip(idx, batch_runs, strict=True))
        for r in batch_runs:  # a driver's leader, checked run by run (raccon sumo's)
            for rec in r.get("lead_physics") or ():
                if rec not in physics:
                    physics.append(rec)

    waiting: list[tuple[int, list[dict[str, Any]]]] = []
    benign_left = n_benign
    with shards(workers) as pool:
        for k, batch_runs in _drive_batches(pool, scenarios, batches, job, progress, total):
            if k >= n_benign and benign_left:
                waiting.append((k, batch_runs))
                continue
            take(k, batch_runs)
            if k < n_benign:
                benign.update((benign_key(r), r) for r in batch_runs)
                benign_left -= 1
                if not benign_left:
                    for w in waiting:
                        take(*w)
                    waiting.clear()
    result = {
        "schema": "raccon.results/1",
        "strategy": next(iter(benign.values()))["strategy"] if benign else None,
        "duration_s": duration_s,
        "world": world.model_dump(),
        "attacks": [a.model_dump(mode="json") for a in campaign.attacks] if campaign else [],
        "physics_warnings": physics,
        "report_warnings": reports,
        "n_runs": total,
        "groups": groups.rows(),
        "runs": [kept[i] for i in range(total)] if keep else None,
    }
    if writer is not None and out_dir is not None:
        result["runs_dataset"] = str(writer.finish().relative_to(out_dir))
        (out_dir / "results.json").write_text(json.dumps(jsonable(result), indent=1))
    return result


class Driver(Protocol):
    """Drives a batch in place of :func:`~raccon.world.simulation.simulate` (picklable: it
    goes to the workers): the batch's result, and per run what the driver adds to its
    summary."""

    def drive(self, chunk: Sequence[Scenario], strategy: Strategy, world: WorldConfig,
              duration_s: float, record_traces: bool,
              progress: Callable[[int, int], None] | None
              ) -> tuple[BatchResult, list[dict[str, Any]]]: ...


_Job = tuple[Any, WorldConfig, float, bool, Path | None, set[str], Driver | None]


def _drive_batches(pool: Shards, scenarios: list[Scenario], batches: list[list[int]],
                   job: _Job, progress: ProgressFn | None,
                   total: int) -> Iterator[tuple[int, list[dict[str, Any]]]]:
    """``(k, runs of batch k)`` as the batches complete, with ``progress`` as runs are
    driven."""
    chunks = [[scenarios[i] for i in idx] for idx in batches]
    done = 0
    if pool.in_process:  # in this process: progress within each batch
        for k, chunk in enumerate(chunks):
            def _progress(d: int, n: int, _c: int = len(chunk), _done: int = done) -> None:
                if progress is not None:
                    progress((_done + _c * d / max(n, 1)) / max(total, 1))

            runs = _run_chunk(chunk, *job, progress=_progress)
            done += len(chunk)
            yield k, runs
        return
    for k, runs in pool.completed(_run_chunk, chunks, *job):
        done += len(chunks[k])
        if progress is not None:
            progress(done / max(total, 1))
        yield k, runs


def _run_chunk(chunk: list[Scenario], strategy: str | Callable[[], Strategy],
               world: WorldConfig, duration_s: float, traces: bool, out_dir: Path | None,
               flagged: set[str], driver: Driver | None,
               progress: Callable[[int, int], None] | None = None) -> list[dict[str, Any]]:
    """Drive one batch and summarise its runs (writing their traces when ``traces``)."""
    strat = make_strategy(strategy) if isinstance(strategy, str) else strategy()
    extras: list[dict[str, Any]] = [{} for _ in chunk]
    if driver is None:
        res = simulate(chunk, strat, world, duration_s, record_traces=traces,
                       progress=progress)
    else:
        res, extras = driver.drive(chunk, strat, world, duration_s, traces, progress)
    batch_runs = summarize_batch(res)
    for r, extra in zip(batch_runs, extras, strict=True):
        r["lead_exceeds_d_max"] = r["env"] in flagged
        r.update(extra)
    if traces and out_dir is not None:
        _write_traces(res, batch_runs, out_dir)
    return batch_runs


def _write_traces(res: BatchResult, runs: list[dict[str, Any]], out_dir: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from raccon.reports.graphics import plot_run

    (out_dir / "traces").mkdir(exist_ok=True)
    (out_dir / "plots").mkdir(exist_ok=True)
    for b, run in enumerate(runs):
        tr = res.trace(b)
        stem = run_file_stem(run["env"], run["attack"], run["strategy"], run["seed"])
        table = pa.table({name: tr[:, i] for i, name in enumerate(lay.TRACE_COLUMNS)})
        table = table.replace_schema_metadata({
            "raccon.run": json.dumps(jsonable({k: v for k, v in run.items()
                                                if not isinstance(v, dict)}))})
        path = out_dir / "traces" / f"{stem}.parquet"
        pq.write_table(table, path)
        run["trace"] = str(path.relative_to(out_dir))
        png = out_dir / "plots" / f"{stem}.png"
        plot_run(tr, run, png)
        run["plot"] = str(png.relative_to(out_dir))
