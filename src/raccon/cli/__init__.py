"""The ``raccon`` command line. Each command parses its options and calls one library function.

``main(argv) -> int`` runs it without exiting, so tests call it directly.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import pydantic
import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from raccon.attacks.spec import (
    Campaign,
    CampaignError,
    builtin_campaign,
    campaign_from,
)
from raccon.cli import options as opt
from raccon.evaluation.campaign import PhysicsWarning
from raccon.world.executor import Shards, WorkerError, executor

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="raccon: resilient CACC against V2V attacks.")
data_app = typer.Typer(no_args_is_help=True, help="Build and validate data sets.")
app.add_typer(data_app, name="data")

console = Console(width=None if sys.stdout.isatty() else 160)
err_console = Console(stderr=True, soft_wrap=True)


class UserError(Exception):
    """An error caused by the user's input; printed without a traceback."""


#: the optional dependencies by import name -> the extras of pyproject.toml that provide them
#: (the first is named, unless the command belongs to another one of them)
EXTRA_MODULES: dict[str, tuple[str, ...]] = {
    "torch": ("train",), "sklearn": ("train",),
    "fastapi": ("fleet",), "uvicorn": ("fleet",), "sqlalchemy": ("fleet",),
    "psycopg": ("fleet",),
    "httpx": ("vehicle", "fleet"), "cryptography": ("vehicle", "fleet"),
    "tuf": ("vehicle", "fleet"), "securesystemslib": ("vehicle", "fleet"),
    "nevergrad": ("redteam",), "ray": ("ray",), "gymnasium": ("rl",),
    "libsumo": ("sumo",), "sumo": ("sumo",),
}


def installed(module: str) -> bool:
    """Whether ``module`` can be imported (found on the path; not blocked in sys.modules)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):  # a parent that fails, or a module without a spec
        return module in sys.modules and sys.modules[module] is not None


def require(*modules: str) -> None:
    """Fail now, before any work, when an optional dependency is missing: the
    ``ModuleNotFoundError`` that :func:`main` turns into ``this command needs the ... extra``."""
    for module in modules:
        if not installed(module):
            raise ModuleNotFoundError(f"No module named {module!r}", name=module)


@contextmanager
def progress_bar(description: str) -> Iterator[Callable[[float], None]]:
    """A rich progress bar driven by a fraction-done callback."""
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                  TextColumn("{task.percentage:>5.1f}%"), TimeElapsedColumn(),
                  TimeRemainingColumn(), console=err_console, transient=False) as prog:
        task = prog.add_task(description, total=1.0)

        def update(frac: float) -> None:
            prog.update(task, completed=min(1.0, max(0.0, frac)))

        yield update
        prog.update(task, completed=1.0)


resolve_campaign = campaign_from
"""A campaign file path, or ``builtin:NAME`` (:func:`raccon.attacks.spec.campaign_from`)."""


def _only(campaign: Campaign | None, names: Sequence[str]) -> Campaign:
    """``campaign`` with only the attacks ``names`` (``--only``)."""
    if campaign is None:
        raise UserError("--only: give --attacks, the campaign to choose from")
    try:
        return campaign.only(names)
    except CampaignError as err:
        raise UserError(f"--only: {err}") from None


def _world(lag_s: float | None, platoon: int, ego_index: int | None,
           drive: str = "ego") -> Any:
    from raccon.world.config import VehicleConfig, WorldConfig

    kwargs: dict[str, Any] = {"platoon_size": platoon, "ego_index": ego_index,
                              "strategy_drives": drive}
    if lag_s is not None:
        kwargs["vehicle"] = VehicleConfig(lag_s=lag_s)
    return WorldConfig(**kwargs)


EnvOpt = Annotated[str, typer.Option("--env", help="one name, a comma-separated list, or 'all'")]
DriveOpt = Annotated[str, typer.Option(
    "--drive", parser=opt.DRIVE, help="ego: the strategy drives the ego, the other "
    "followers run naive CACC; all: it drives every follower of the string")]
SeedOpt = Annotated[int, typer.Option("--seed", parser=opt.SEED, help="0 <= seed < 2^63")]
WorkersOpt = Annotated[int | None, typer.Option(
    "--workers", parser=opt.WORKERS, help="processes on this machine (default: every core, "
    "or $RACCON_WORKERS), or tasks at once on a Ray cluster (default: its CPUs); results "
    "are the same for any number and either executor")]

# the options raccon simulate and raccon sumo share
CampaignOpt = Annotated[str | None, typer.Option(
    "--attacks", help="campaign file (YAML/JSON) or builtin:NAME")]
StrategyOpt = Annotated[str, typer.Option("--strategy")]
ReplicatesOpt = Annotated[int, typer.Option("--replicates", parser=opt.REPLICATES,
                                            help="seeds seed..seed+R-1")]
LagOpt = Annotated[float | None, typer.Option("--lag-s", parser=opt.ANY_FLOAT,
                                              help="actuator lag (s)")]
PlatoonOpt = Annotated[int, typer.Option("--platoon", parser=opt.PLATOON,
                                         help="vehicles in the string")]
EgoIndexOpt = Annotated[int | None, typer.Option("--ego-index", parser=opt.EGO_INDEX)]
NoTracesOpt = Annotated[bool, typer.Option("--no-traces")]
ModelOpt = Annotated[Path | None, typer.Option(
    "--model", help="model bundle, for --strategy raccon or degrade_acc")]
PredictorOpt = Annotated[str | None, typer.Option(
    "--predictor", help="paper or trusted (default: the bundle's)")]
OnlyOpt = Annotated[list[str] | None, typer.Option(
    "--only", help="run only the campaign's attack of this name (repeatable)")]

ExecutorOpt = Annotated[str, typer.Option(
    "--executor", help="local: processes on this machine; ray: a Ray cluster (at "
    "--ray-address or $RAY_ADDRESS, else a local one for the run; pip install -e \".[ray]\")")]
RayAddressOpt = Annotated[str | None, typer.Option(
    "--ray-address", help="a running Ray cluster's address (ray start --head prints it), "
    "or auto; with --executor ray")]


@contextmanager
def _executor(workers: int | None, name: str, ray_address: str | None) -> Iterator[Shards]:
    """The pool of ``--workers``, ``--executor`` and ``--ray-address``: ``--workers``
    defaults to ``$RACCON_WORKERS``, else every core (local), or the cluster's CPUs (Ray)."""
    if name == "ray":
        require("ray")
    with executor(name, workers, ray_address) as pool:
        yield pool


REDTEAM_ENVS = ("highway-day-clear,highway-night-rainy,suburban-day-windy,suburban-night-snowy,"
                "city-day-rainy,city-night-clear")
"""Six environments for ``raccon redteam``: each road type, day and night, four weathers."""

LEAD_MARGIN_S = 1.0
"""A drive behind a recorded lead trace stops this long before the trace ends."""
MIN_DRIVE_S = 0.6
"""The shortest drive (0.01 min, the smallest --minutes of simulate and evaluate)."""


def _drive_seconds(minutes: float, lead: Any) -> float:
    """The drive length: ``minutes``, cut to the lead trace (which must be long enough)."""
    duration = minutes * 60.0
    if lead is None:
        return duration
    shortest = LEAD_MARGIN_S + MIN_DRIVE_S
    if not lead.duration_s >= shortest:
        raise UserError(
            f"lead trace {lead.source}: too short, it lasts {lead.duration_s:.2f} s; it must "
            f"last at least {shortest:g} s (a drive of at least {MIN_DRIVE_S:g} s, stopping "
            f"{LEAD_MARGIN_S:g} s before the trace ends)")
    return min(duration, lead.duration_s - LEAD_MARGIN_S)


@app.command()
def envs(as_json: Annotated[bool, typer.Option("--json")] = False) -> int:
    """List the 24 driving environments and their parameters."""
    from raccon.world.environments import ENVIRONMENTS

    if as_json:
        console.print_json(json.dumps([e.describe() for e in ENVIRONMENTS.values()]))
        return 0
    table = Table(title="driving environments")
    for col in ("name", "mu", "D_max m/s²", "cruise m/s", "signals m", "hard brakes/min",
                "wind gust m/s", "radar noise x"):
        table.add_column(col)
    for e in ENVIRONMENTS.values():
        table.add_row(e.name, f"{e.friction_mu:.2f}", f"{e.d_max_mps2:.2f}",
                      f"{e.cruise_speed_mps:.1f}", str(e.signal_spacing_m or "-"),
                      f"{e.hard_brake_rate_per_min:.2f}", f"{e.wind_gust_std_mps:.1f}",
                      f"{e.radar_noise_factor:.1f}")
    console.print(table)
    return 0


def _lead(lead_trace: str | None, real: Path | None) -> Any:
    if lead_trace is None:
        return None
    from raccon.world.traces import parse_lead_trace

    return parse_lead_trace(lead_trace, real)


def print_runs(runs: Sequence[dict[str, Any]] | None, title: str,
               groups: Sequence[dict[str, Any]] = ()) -> None:
    """A table of runs; with several environments (or no runs kept: a large campaign), one
    row per attack and strategy, from ``groups`` (:class:`AttackGroups`' rows)."""
    table = Table(title=title)
    if runs is not None and len({r["env"] for r in runs}) <= 1:
        cols: tuple[str, ...] = ("env", "attack", "strategy", "collision", "min THW s",
                                 "<0.55 %", "0.55-0.75 %", ">0.75 %", "min TTC s", "severity")
        for c in cols:
            table.add_column(c)
        for r in runs:
            thw = r["thw"]
            table.add_row(
                r["env"], r["attack"], r["strategy"],
                f"yes @ {r['collision_time_s']:.1f}s" if r["collision"] else "no",
                _f(thw["min_s"]), _f(thw["below_pct"], 1), _f(thw["band_pct"], 1),
                _f(thw["above_pct"], 1), _f(r["min_ttc_s"], 1), r["severity"])
    else:
        cols = ("attack", "strategy", "envs", "runs", "collisions", "min THW s",
                "mean <0.55 %", "mean >0.75 %", "severe runs")
        for c in cols:
            table.add_column(c)
        for g in groups:
            table.add_row(g["attack"], g["strategy"], str(g["envs"]), str(g["runs"]),
                          str(g["collisions"]), _f(g["thw_min_s"]),
                          _f(g["mean_below_0.55_pct"], 1), _f(g["mean_above_0.75_pct"], 1),
                          str(g["severe"]))
    console.print(table)


def print_physics_warnings(result: dict[str, Any]) -> None:
    """Say on the console which environments cannot deliver the lead trace's braking."""
    for w in result.get("physics_warnings", []):
        err_console.print(
            f"warning: lead trace {w['trace']} brakes at {w['peak_decel_mps2']:.2f} m/s^2 "
            f"(t = {w['at_s']:.1f} s), beyond what the road of {w['env']} allows "
            f"({w['d_max_mps2']:.2f} m/s^2): collisions there, benign runs included, are "
            "the road's, not the controller's (results.json: physics_warnings)",
            style="yellow", markup=False, highlight=False)
    for w in result.get("report_warnings", []):
        err_console.print(
            f"warning: lead trace {w['trace']} reports an acceleration of the opposite sign "
            f"to its speed's change {w['opposite_sign_pct']:.1f} % of the time (RMS "
            f"{w['rms_mps2']:.2f} m/s^2): its messages contradict its motion, so flags "
            "behind it are not all false (results.json: report_warnings)",
            style="yellow", markup=False, highlight=False)


def _f(x: float | None, nd: int = 3) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    env: EnvOpt = "highway-day-clear",
    attacks: CampaignOpt = None,
    strategy: StrategyOpt = "naive_cacc",
    seed: SeedOpt = 0,
    replicates: ReplicatesOpt = 1,
    lag_s: LagOpt = None,
    platoon: PlatoonOpt = 2,
    ego_index: EgoIndexOpt = None,
    drive: DriveOpt = "ego",
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.01),
                                           help="0.01 to 1440 (24 h)")] = 15.0,
    lead_trace: Annotated[str | None, typer.Option(
        "--lead-trace", help="CSV path, carma:RUN[:VEHICLE] or ngsim:LANE[:ROW]")] = None,
    real: Annotated[Path | None, typer.Option("--real", help="real data directory")] = None,
    no_traces: NoTracesOpt = False,
    model: ModelOpt = None,
    predictor: PredictorOpt = None,
    only: OnlyOpt = None,
    workers: WorkersOpt = None,
    executor_name: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
) -> int:
    """Run every attack of a campaign (and a benign run) in each environment."""
    lead = _lead(lead_trace, real)
    return _campaign_command(
        "simulate", out, env, attacks, strategy, seed, replicates, only,
        _world(lag_s, platoon, ego_index, drive), lead, _drive_seconds(minutes, lead),
        not no_traces, model, predictor, workers, executor_name, ray_address)


def _campaign_command(name: str, out: Path, env: str, attacks: str | None, strategy: str,
                      seed: int, replicates: int, only: list[str] | None, world: Any,
                      lead: Any, duration: float, traces: bool, model: Path | None,
                      predictor: str | None, workers: int | None, executor_name: str,
                      ray_address: str | None, driver: Any = None) -> int:
    """``raccon simulate`` and ``raccon sumo``: a campaign, its table and its files."""
    from raccon.evaluation.campaign import run_campaign
    from raccon.world.environments import parse_env_list
    from raccon.world.strategies import StrategySpec, make_strategy

    seeds = opt.check_seeds(seed, replicates)
    env_list = parse_env_list(env)
    campaign = resolve_campaign(attacks) if attacks else None
    if only:
        campaign = _only(campaign, only)
    make_strategy(strategy, model=model, predictor=predictor)  # fail early on bad options
    # the bundle's absolute path: a worker (a Ray one included) may run from elsewhere
    factory = StrategySpec(strategy, (("model", model.resolve() if model else None),
                                      ("predictor", predictor)))
    with _executor(workers, executor_name, ray_address) as pool, \
            progress_bar(name) as update:
        result = run_campaign(campaign, env_list, factory, seeds=seeds,
                              world=world, duration_s=duration, lead=lead, out_dir=out,
                              traces=traces, progress=update, workers=pool, driver=driver)
    print_runs(result["runs"], f"{result['n_runs']} runs, {duration:.0f} s each",
               result["groups"])
    print_physics_warnings(result)
    if driver is not None and result["runs"] is not None:  # how the SUMO drives ended
        ends: dict[str, list[float]] = {}
        for r in result["runs"]:
            end_t = r["sumo"]["end_t_s"]
            ends.setdefault(r["sumo"]["end"], []).append(duration if end_t is None else end_t)
        for why, ts in ends.items():
            console.print(f"SUMO: {len(ts)} drive(s) ended after {min(ts):.1f}"
                          + (f"-{max(ts):.1f}" if max(ts) > min(ts) + 0.05 else "")
                          + f" s: {'their duration' if why == 'duration' else why}")
    console.print(f"results: {out / 'results.json'}; every run: {out / 'runs'} (Parquet)")
    return 0


@app.command()
def sumo(
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    sumocfg: Annotated[str, typer.Option(
        "--sumocfg", help="a SUMO configuration (*.sumocfg) or builtin:highway-waves")
    ] = "builtin:highway-waves",
    leader: Annotated[str, typer.Option(
        "--leader", help="the SUMO vehicle the string follows")] = "leader",
    env: EnvOpt = "highway-day-clear",
    attacks: CampaignOpt = None,
    strategy: StrategyOpt = "naive_cacc",
    seed: SeedOpt = 0,
    replicates: ReplicatesOpt = 1,
    lag_s: LagOpt = None,
    platoon: PlatoonOpt = 2,
    ego_index: EgoIndexOpt = None,
    drive: DriveOpt = "ego",
    minutes: Annotated[float, typer.Option(
        "--minutes", parser=opt.minutes(0.01),
        help="0.01 to 1440; a drive ends sooner if the leader leaves")] = 10.0,
    warmup_s: Annotated[float, typer.Option(
        "--warmup-s", parser=opt.ANY_FLOAT,
        help="the most SUMO seconds to wait for room behind the leader")] = 3600.0,
    sumo_arg: Annotated[list[str] | None, typer.Option(
        "--sumo-arg", help="one more SUMO option, e.g. --sumo-arg=--time-to-teleport=-1 "
        "(repeatable)")] = None,
    no_traces: NoTracesOpt = False,
    model: ModelOpt = None,
    predictor: PredictorOpt = None,
    only: OnlyOpt = None,
    workers: WorkersOpt = None,
    executor_name: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
) -> int:
    """Follow a vehicle of a SUMO scenario: SUMO drives the leader and the traffic, raccon
    the string behind it (V2V, attacks, sensors, COMP, ACM, the strategy), shown back in
    SUMO so the traffic behind reacts. Writes what raccon simulate writes, each run with
    its SUMO side (`sumo`). Needs the sumo extra."""
    from raccon.sumo.cosim import SumoScenario, libsumo, resolve_sumocfg, sumo_binary

    libsumo(), sumo_binary()  # the sumo extra, here rather than in each worker
    if not (math.isfinite(warmup_s) and warmup_s > 0):
        raise UserError(f"--warmup-s: got {warmup_s!r}; expected a positive number of "
                        "seconds")
    from raccon.world.environments import parse_env_list
    from raccon.world.strategies import make_strategy

    scenario = SumoScenario(resolve_sumocfg(sumocfg), leader, warmup_s, sumocfg,
                            tuple(sumo_arg or ()))
    world = _world(lag_s, platoon, ego_index, drive)
    # once, here: a leader that is not there, or never has room, is said before any drive
    scenario.check(world, parse_env_list(env)[0], seed,
                   make_strategy(strategy, model=model, predictor=predictor))
    return _campaign_command(
        "sumo", out, env, attacks, strategy, seed, replicates, only, world, None,
        minutes * 60.0, not no_traces, model, predictor, workers, executor_name, ray_address,
        driver=scenario)


@app.command()
def evaluate(
    model: Annotated[Path, typer.Option("--model", help="model bundle directory")],
    out: Annotated[Path, typer.Option("--out")],
    attacks: Annotated[str | None, typer.Option(
        "--attacks", help="campaign files or builtin:NAME, comma-separated (default: all "
        "built-in suites)")] = None,
    env: EnvOpt = "all",
    seed: Annotated[int, typer.Option("--seed", parser=opt.SEED,
                                      help="default 1: not the data set's seed")] = 1,
    replicates: Annotated[int, typer.Option("--replicates", parser=opt.REPLICATES)] = 1,
    lag_s: Annotated[float | None, typer.Option("--lag-s", parser=opt.ANY_FLOAT)] = None,
    platoon: Annotated[int, typer.Option("--platoon", parser=opt.PLATOON)] = 2,
    ego_index: Annotated[int | None, typer.Option("--ego-index", parser=opt.EGO_INDEX)] = None,
    drive: DriveOpt = "ego",
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.01),
                                           help="0.01 to 1440 (24 h)")] = 15.0,
    lead_trace: Annotated[str | None, typer.Option("--lead-trace")] = None,
    real: Annotated[Path | None, typer.Option("--real")] = None,
    no_traces: Annotated[bool, typer.Option("--no-traces", help="no example figures")] = False,
    paper_design: Annotated[bool, typer.Option(
        "--paper-design", help="also drive raccon_paper: the paper's design, without v2's "
        "Message Checker, stopping guard and lag identification")
    ] = False,
    workers: WorkersOpt = None,
    executor_name: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
) -> int:
    """RACCON, degrade-to-ACC and naive CACC against attack suites, with detection scores."""
    from raccon.evaluation.evaluate import evaluate as run_evaluation
    from raccon.evaluation.evaluate import resolve_suites
    from raccon.onboard.bundle import load_bundle
    from raccon.world.environments import parse_env_list

    seeds = opt.check_seeds(seed, replicates)
    env_list = parse_env_list(env)
    world = _world(lag_s, platoon, ego_index, drive)
    suites = resolve_suites(attacks)
    lead = _lead(lead_trace, real)
    duration = _drive_seconds(minutes, lead)
    bundle = load_bundle(model)
    with _executor(workers, executor_name, ray_address) as pool, \
            progress_bar("evaluate") as update:
        result = run_evaluation(bundle, suites, env_list, seeds=seeds,
                                world=world, duration_s=duration,
                                lead=lead, out_dir=out, progress=update,
                                examples=not no_traces, real_dir=real,
                                paper_design=paper_design, workers=pool)
    from raccon.reports.evaluation import goals_markdown

    console.print(goals_markdown(result["goals"]), markup=False)
    print_physics_warnings(result)
    console.print(f"report: {out / 'report.md'}; results: {out / 'results.json'}; every "
                  f"run: {out / 'runs'} (Parquet)")
    return 0


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out")],
    quick: Annotated[bool, typer.Option("--quick", help="6 envs, short drives, few epochs")
                     ] = False,
    only: Annotated[str | None, typer.Option(
        "--only", help="comma-separated experiments: validation, architectures, "
        "fnn-vs-tdnn, global-vs-env, impact, thresholds, resiliency, subversion, and beyond "
        "the paper platoon, tradeoff")] = None,
    data: Annotated[Path | None, typer.Option("--data", help="reuse a data set")] = None,
    model: Annotated[Path | None, typer.Option("--model", help="reuse a model bundle")] = None,
    real: Annotated[Path | None, typer.Option("--real", help="real data sets")] = None,
    env: Annotated[str | None, typer.Option("--env", help="override the environments")] = None,
    workers: WorkersOpt = None,
    executor_name: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
) -> int:
    """Every experiment of the paper into one report (index.md, index.html, tables)."""
    from raccon.experiments.reproduce import parse_only
    from raccon.experiments.reproduce import reproduce as run_reproduce
    from raccon.world.environments import parse_env_list

    require("torch", "sklearn")  # it trains models (and compares with scikit-learn's)
    names = parse_only(only)
    envs_ = parse_env_list(env) if env is not None else None  # --env "" is refused
    with _executor(workers, executor_name, ray_address) as pool, \
            Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                     TextColumn("{task.percentage:>5.1f}%"), TimeElapsedColumn(),
                     console=err_console) as prog:
        tasks: dict[str, Any] = {}

        def update(stage: str, frac: float) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(stage, total=1.0)
            prog.update(tasks[stage], completed=frac)

        path = run_reproduce(out, quick=quick, only=names, data_dir=data, model_dir=model,
                             real_dir=real, envs=envs_, progress=update, workers=pool)
    console.print(f"report: {path} and {path.with_suffix('.html')}")
    return 0


@app.command()
def redteam(
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    defence: Annotated[str, typer.Option(
        "--defence", help="strategies, comma-separated: naive_cacc, acc, degrade_acc, raccon, "
        "raccon_paper (the paper's design), raccon[paper] (v2 with the paper's predictor)")
    ] = "raccon",
    model: Annotated[Path | None, typer.Option(
        "--model", help="model bundle, for raccon, raccon_paper and degrade_acc")] = None,
    env: EnvOpt = REDTEAM_ENVS,
    objective: Annotated[str, typer.Option(
        "--objective", parser=opt.OBJECTIVE, help="safety or efficiency")] = "safety",
    stealth: Annotated[bool, typer.Option(
        "--stealth", help="penalise the defence's detections; biases in units of its "
        "thresholds (white box)")] = False,
    budget: Annotated[int, typer.Option("--budget", parser=opt.BUDGET,
                                        help="drives per environment and method")] = 200,
    optimizer: Annotated[str, typer.Option(
        "--optimizer", help="a nevergrad optimizer (default TwoPointsDE)")] = "TwoPointsDE",
    population: Annotated[int, typer.Option(
        "--population", parser=opt.POPULATION, help="attacks per generation")] = 50,
    seed: SeedOpt = 0,
    lag_s: Annotated[float | None, typer.Option("--lag-s", parser=opt.ANY_FLOAT,
                                                help="actuator lag (s)")] = None,
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.1),
                                           help="drive length, 0.1 to 1440")] = 5.0,
    workers: WorkersOpt = None,
    executor_name: ExecutorOpt = "local",
    ray_address: RayAddressOpt = None,
) -> int:
    """Search for the worst attack against each defence, beside random search (same budget)."""
    from raccon.redteam.report import write_outputs
    from raccon.redteam.search import (
        Defences,
        RedTeamConfig,
        check_optimizer,
        parse_defence,
        run_redteam,
        thresholds,
    )
    from raccon.world.environments import parse_env_list

    require("nevergrad")
    names = tuple(d.strip() for d in defence.split(","))
    factory = Defences(model)  # NAME or NAME[PREDICTOR]; each process loads the bundle once

    for name in names:  # fail early: an unknown strategy, predictor or optimizer, no bundle
        strat = factory(name)
        if parse_defence(name)[1] is not None and getattr(strat, "bundle", None) is None:
            raise UserError(f"--defence {name}: {parse_defence(name)[0]} has no predictor "
                            "to choose (only a defence with a bundle does)")
        thresholds(strat, parse_env_list(env), True)
    check_optimizer(optimizer, budget, population)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / ".write-check").write_text("")
        (out / ".write-check").unlink()
    except OSError as err:
        raise UserError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    cfg = RedTeamConfig(defences=names, envs=tuple(parse_env_list(env)),
                        objective=objective,  # type: ignore[arg-type]  # checked by its parser
                        stealth=stealth, budget=budget, optimizer=optimizer, seed=seed,
                        world=_world(lag_s, 2, None), duration_s=minutes * 60.0,
                        population=population, model=model)

    with _executor(workers, executor_name, ray_address) as pool, \
            progress_bar("redteam") as update:
        result = run_redteam(cfg, factory, progress=update, workers=pool)
    summary = write_outputs(result, out, factory)
    table = Table(title=f"worst {objective} attack found{' (stealth)' if stealth else ''}")
    for col in ("defence", "collisions found", "worst THW min (s)", "worst above 0.75 s (%)",
                "search beat random (where harm possible)"):
        table.add_column(col)
    for name, d in summary["defences"].items():
        table.add_row(name, f"{d['collisions_found']}/{len(cfg.envs)}",
                      _f(d["worst_thw_min_s"], 2), _f(d["worst_above_0.75_pct"], 1),
                      f"{d['search_beats_random_envs']}/{d['harm_possible_envs']}")
    console.print(table)
    console.print(f"report: {out / 'report.md'}; worst attacks: {out / 'worst.yaml'}")
    return 0


#: worlds ``raccon data build`` mixes by default (15 minutes: 150 s in each of 6 worlds)
DEFAULT_WORLDS = 6


@data_app.command("build")
def data_build(
    out: Annotated[Path, typer.Option("--out")],
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.1),
                                           help="per environment, 0.1 to 1440 (24 h)")] = 15.0,
    env: EnvOpt = "all",
    seed: SeedOpt = 0,
    lag_s: Annotated[float | None, typer.Option("--lag-s", parser=opt.ANY_FLOAT)] = None,
    worlds: Annotated[int, typer.Option(
        "--worlds", parser=opt.WORLDS, help="drive each environment in this many worlds "
        "(the given one, then random lags, loads, drag, noise and offsets, every second one "
        "with the ego third in a string of three), minutes/worlds each, so that the "
        "detector trained on it holds in worlds it was not trained in; 1 (the given world "
        "only) to 64")] = DEFAULT_WORLDS,
    workers: Annotated[int | None, typer.Option(
        "--workers", parser=opt.WORKERS, help="processes, each driving and writing six "
        "environments at a time (default: every core, or $RACCON_WORKERS); the files are the "
        "same")] = None,
) -> int:
    """Simulate benign CACC in each environment and write the Parquet data set."""
    from raccon.data.dataset import build_dataset
    from raccon.world.environments import parse_env_list
    from raccon.world.executor import default_workers

    env_list = parse_env_list(env)
    world = _world(lag_s, 2, None)
    with progress_bar("data build") as update:
        manifest = build_dataset(out, env_list, minutes, seed, world, progress=update,
                                 worlds=worlds,
                                 workers=default_workers() if workers is None else workers)
    rows = sum(f["rows"] for f in manifest["files"].values())
    mixed = len(manifest["worlds"] or [None])
    console.print(f"{len(manifest['files'])} environments, {rows} rows -> {out} "
                  f"(content {manifest['content_sha256'][:12]}); {mixed} world(s), "
                  f"{manifest['driven_s_per_env']:.0f} s per environment")
    return 0


@data_app.command("validate")
def data_validate(
    out: Annotated[Path, typer.Option("--out")],
    real: Annotated[Path | None, typer.Option(
        "--real", help="directory with carma/ and ngsim-i80/ (default: the subsets shipped "
        "with raccon)")] = None,
    env: EnvOpt = "all",
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.1),
                                           help="per environment, 0.1 to 1440 (24 h)")] = 15.0,
    seed: SeedOpt = 0,
) -> int:
    """Compare the generator's leaders with real recorded driving; write a report."""
    from raccon.data.validation import run_validation
    from raccon.world.environments import parse_env_list

    env_list = parse_env_list(env)
    with console.status("validating the generator against real driving"):
        path = run_validation(real, out, envs=env_list, minutes=minutes, seed=seed)
    console.print(f"report: {path}")
    return 0


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out")] = Path("demo-out"),
    minutes: Annotated[float, typer.Option("--minutes", parser=opt.minutes(0.1),
                                           help="0.1 to 1440 (24 h)")] = 3.0,
) -> int:
    """A light tour: quick data set, a few attacks on CACC and ACC, then RACCON on them."""
    from raccon.data.dataset import build_dataset
    from raccon.evaluation.campaign import run_campaign
    from raccon.world.config import WorldConfig
    from raccon.world.environments import ENVIRONMENTS, parse_env_list

    with progress_bar("data set (24 environments, quick)") as update:
        manifest = build_dataset(out / "dataset", list(ENVIRONMENTS.values()), 3.0, 0,
                                 progress=update)
    rows = sum(f["rows"] for f in manifest["files"].values())
    console.print(f"data set: {rows} rows in {len(manifest['files'])} environments "
                  f"-> {out / 'dataset'}")
    envs_ = parse_env_list("highway-day-clear,suburban-night-rainy,city-day-snowy")
    runs: list[dict[str, Any]] = []
    for strat in ("naive_cacc", "acc"):
        with progress_bar(f"attacks vs {strat}") as update:
            res = run_campaign(builtin_campaign("demo"), envs_, strat, world=WorldConfig(),
                               duration_s=minutes * 60, out_dir=out / "simulate" / strat,
                               progress=update)
        runs.extend(res["runs"])
    for e in envs_:
        print_runs([r for r in runs if r["env"] == e.name], f"{e.name}, {minutes:g} min")
    console.print(f"plots: {out / 'simulate'}/*/plots, results: {out / 'simulate'}/*/results.json")
    if not installed("torch"):  # raccon.training imports torch only once it trains: ask
        console.print('torch is not installed (pip install -e ".[train]"): skipping RACCON',
                      markup=False, highlight=False)
        return 0
    import shutil

    from raccon.evaluation.evaluate import evaluate as run_evaluation
    from raccon.evaluation.evaluate import resolve_suites
    from raccon.reports.evaluation import goals_markdown
    from raccon.training.train import train_bundle

    shutil.rmtree(out / "model", ignore_errors=True)  # the demo's own scratch bundle
    with progress_bar("train RACCON's models (quick)") as update:
        model = train_bundle(out / "dataset", out / "model", epochs=5, progress=update)
    with progress_bar("RACCON vs degrade-to-ACC vs naive CACC") as update:
        result = run_evaluation(model, resolve_suites("builtin:paper-collision,"
                                                      "builtin:closed-loop"), envs_,
                                duration_s=minutes * 60, out_dir=out / "evaluate",
                                progress=update)
    console.print(goals_markdown(result["goals"]), markup=False)
    console.print(f"RACCON report: {out / 'evaluate' / 'report.md'}")
    return 0


from raccon.cli import fleet_cmd, train_cmd  # noqa: E402,F401,I001  (register their commands)
import raccon.onboard.strategy  # noqa: E402,F401  (registers the on-board strategies, installed or not)


def _extra_of(err: ImportError, argv: Sequence[str]) -> tuple[str, str] | None:
    """(module, extra) when ``err`` is about an optional dependency, else None."""
    name = err.name or ""
    root = name.split(".")[0]
    extras = EXTRA_MODULES.get(root)
    if not extras:
        return None
    command = next((a for a in argv if not a.startswith("-")), "")
    return root, command if command in extras else extras[0]


def _missing_extra_line(err: ImportError, argv: Sequence[str]) -> str | None:
    """The one-line error for an optional dependency that is missing or broken."""
    found = _extra_of(err, argv)
    if found is None:
        return None
    module, extra = found
    install = f'pip install -e ".[{extra}]"'
    if isinstance(err, ModuleNotFoundError):
        return f"error: this command needs the '{extra}' extra: {install}"
    # present but failing to import (a broken or mismatched installation)
    return (f"error: this command needs the '{extra}' extra, but importing {module} failed "
            f"({err}); reinstall it: {install}")


def _usage_line(err: typer.TyperException) -> str:
    """One line for a usage error: the command, the problem, where to find help."""
    ctx = getattr(err, "ctx", None)
    path = ctx.command_path if ctx is not None else "raccon"
    return f"{path}: error: {err.format_message()} (see '{path} --help')"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status instead of exiting.

    A usage error (unknown option, missing or malformed value) prints one line and returns 2;
    an error in the user's input files or values prints one line and returns 2 as well, and
    so does a command whose optional dependencies are not installed (``this command needs the
    'train' extra: pip install -e ".[train]"``, see :data:`EXTRA_MODULES`); nothing prints a
    traceback.
    """
    args = list(argv) if argv is not None else sys.argv[1:]
    try:
        with warnings.catch_warnings():
            # said once, in the console's words, by print_physics_warnings
            warnings.simplefilter("ignore", PhysicsWarning)
            rv = app(args=args, prog_name="raccon", standalone_mode=False)
    except typer.Exit as e:
        return int(e.exit_code)
    except typer.Abort:
        err_console.print("aborted", markup=False, highlight=False)
        return 1
    except typer.TyperException as e:
        if type(e).__name__ == "NoArgsIsHelpError":  # a bare group: its help, as usage
            e.show(file=sys.stderr)  # type: ignore[attr-defined]
        else:
            err_console.print(_usage_line(e), markup=False, highlight=False)
        return int(getattr(e, "exit_code", 2))
    except ImportError as e:  # ModuleNotFoundError included
        line = _missing_extra_line(e, args)
        if line is None:
            raise  # not an optional dependency: a bug, with its traceback
        err_console.print(line, highlight=False, markup=False)
        return 2
    except (UserError, CampaignError, ValueError, FileNotFoundError, pydantic.ValidationError,
            OSError, WorkerError) as e:
        err_console.print(f"error: {e}", highlight=False, markup=False)
        return 2
    return int(rv) if isinstance(rv, int) else 0


def run() -> None:  # console-script entry point
    sys.exit(main())
