"""``raccon train`` and ``raccon model``: training and bundle inspection (registered on import)."""

from __future__ import annotations

import zipfile
from datetime import UTC
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from raccon.cli import app, console, progress_bar, require
from raccon.cli import options as opt

if TYPE_CHECKING:
    from raccon.onboard.bundle import BundleMeta, ModelBundle

model_app = typer.Typer(no_args_is_help=True, help="Inspect model bundles.")
app.add_typer(model_app, name="model")


def _num(x: Any, nd: int = 3) -> str:
    return f"{x:.{nd}f}" if isinstance(x, int | float) else "-"


def _opt(x: Any) -> str:
    return "-" if x is None else str(x)


def _env_table(meta: BundleMeta, title: str) -> Table:
    """Per environment: test MAE and threshold of each predictor (m/s^2)."""
    per_env: dict[str, dict[str, float]] = {p: dict(t) for p, t in
                                            meta.thresholds.per_env.items()}
    mae_test = meta.metrics.get("mae_test")
    mae: dict[str, Any] = mae_test if isinstance(mae_test, dict) else {}
    preds = [p for p in ("paper", "trusted") if p in per_env or p in mae]
    envs: list[str] = []
    for table in (*per_env.values(), *mae.values()):
        envs.extend(e for e in table if e not in envs)
    t = Table(title=title)
    t.add_column("environment")
    for p in preds:
        t.add_column(f"MAE {p} m/s²", justify="right")
    for p in preds:
        t.add_column(f"thr {p} m/s²", justify="right")
    for env in envs:
        t.add_row(env, *[_num(mae.get(p, {}).get(env)) for p in preds],
                  *[_num(per_env.get(p, {}).get(env)) for p in preds])
    return t


def _load(directory: Path) -> ModelBundle:
    """:func:`load_bundle`, with a truncated ``weights.npz`` reported as a :class:`BundleError`.

    (``load_bundle`` lets ``zipfile.BadZipFile`` and ``EOFError`` through; until it catches
    them itself, the CLI turns them into the same clear error, exit status 2.)
    """
    from raccon.onboard.bundle import BundleError, load_bundle

    try:
        return load_bundle(directory)
    except (zipfile.BadZipFile, EOFError) as err:
        raise BundleError(f"{directory}/weights.npz is missing or corrupt: {err}") from None


@app.command()
def train(
    data: Annotated[Path, typer.Option("--data", help="data set directory (raccon data build)")],
    out: Annotated[Path, typer.Option("--out", help="new model bundle directory")],
    epochs: Annotated[int, typer.Option("--epochs", parser=opt.EPOCHS, help="1 to 10000")] = 30,
    hidden: Annotated[int, typer.Option("--hidden", parser=opt.int_in(1, 4096),
                                        help="hidden tanh units, 1 to 4096")] = 32,
    seed: Annotated[int, typer.Option("--seed", parser=opt.SEED)] = 0,
    target: Annotated[str, typer.Option(
        "--target", help="default (paper: a_E^C, trusted: a_P), comp_accel or v2v_accel")
    ] = "default",
    fixed_thresholds: Annotated[bool, typer.Option(
        "--fixed-thresholds", help="the trusted Predictor's thresholds do not adapt to the "
        "noise and P's jerk the radar measures (as before RACCON v2's adaptation)")] = False,
    jerk_lag_s: Annotated[float | None, typer.Option(
        "--jerk-lag-s", parser=opt.float_in(0.0, 2.0, "s"),
        help="the manoeuvre allowance's filter lag, 0 (none) to 2 s [default: 0.25]")] = None,
    jerk_reference_pct: Annotated[float | None, typer.Option(
        "--jerk-reference-pct", parser=opt.float_in(0.0, 100.0, "%"),
        help="the allowance starts beyond this percentile of P's jerk in the training drives, "
             "0 to 100 [default: 99]")] = None,
    trusted_inputs: Annotated[str | None, typer.Option(
        "--trusted-inputs", parser=opt.one_of("track", "all"),
        help="what the trusted Predictor reads: track (P's radar track alone, none of the "
             "inputs that follow how the ego drives) or all (every trusted feature, as "
             "bundles before) [default: track; all with --target comp_accel]")] = None,
    workers: Annotated[int | None, typer.Option(
        "--workers", parser=opt.WORKERS, help="processes: with 2 or more the two networks "
        "fit at once (default: every core, or $RACCON_WORKERS); the bundle is the same")
    ] = None,
) -> int:
    """Train the paper and trusted Predictors and write a model bundle."""
    from raccon.cli import UserError

    given = [name for name, v in (("--jerk-lag-s", jerk_lag_s),
                                  ("--jerk-reference-pct", jerk_reference_pct)) if v is not None]
    if fixed_thresholds and given:
        raise UserError(f"{', '.join(given)}: the allowance of adaptive thresholds; "
                        "--fixed-thresholds has none")
    require("torch")
    from raccon.onboard.comparator import JERK_REFERENCE_PCT
    from raccon.training.train import JERK_LAG_S, train_bundle
    from raccon.world.executor import default_workers

    with progress_bar("train") as update:
        path = train_bundle(
            data, out, epochs=epochs, hidden=hidden, seed=seed, target=target,
            progress=update, adapt=not fixed_thresholds, trusted_inputs=trusted_inputs,
            workers=default_workers() if workers is None else workers,
            jerk_lag_s=JERK_LAG_S if jerk_lag_s is None else jerk_lag_s,
            jerk_reference_pct=(JERK_REFERENCE_PCT if jerk_reference_pct is None
                                else jerk_reference_pct))
    bundle = _load(path)
    th = bundle.meta.thresholds
    fp = "-" if th.target_fp_pct is None else f"{th.target_fp_pct:g}"
    console.print(_env_table(bundle.meta, f"test MAE and thresholds ({th.method}, "
                                          f"FP <= {fp} % of messages, "
                                          f"{th.persistence_steps} steps)"))
    console.print(f"model {bundle.version} -> {path}")
    return 0


@model_app.command("info")
def model_info(
    directory: Annotated[Path, typer.Argument(help="model bundle directory", metavar="DIR")],
) -> int:
    """Print a bundle's version, data, world, thresholds, metrics and library versions."""
    bundle = _load(directory)  # BundleError -> exit 2 with its message
    meta = bundle.meta
    data, world, th = meta.data, meta.world, meta.thresholds
    sensors, vehicle, v2v = world.sensors, world.vehicle, world.v2v
    schema: str = meta.schema_version
    if bundle.migrated_from is not None:
        schema += (f" (migrated in memory from {bundle.migrated_from}; retrain to write the "
                   f"new format)")
    head = Table(title=f"model bundle {bundle.path}", show_header=False)
    head.add_column("field")
    head.add_column("value")
    rows = [
        ("model version", bundle.version),
        ("bundle schema", schema),
        ("created (UTC)", meta.created_utc.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")),
        ("default predictor", meta.default_predictor),
        ("data set hash", data.manifest_sha256 if data is not None else "-"),
        ("data seed / minutes", f"{_opt(data and data.seed)} / {_opt(data and data.minutes)}"),
        ("actuator lag s", _num(vehicle.lag_s, 2)),
        ("radar noise gap m / speed m/s", f"{_num(sensors.gap_noise_m)} / "
                                          f"{_num(sensors.speed_noise_mps)} "
                                          f"({sensors.noise})"),
        ("radar Hz normal / max", f"{_num(sensors.radar_hz, 0)} / "
                                  f"{_num(sensors.radar_max_hz, 0)}"),
        ("V2V Hz / loss", f"{_num(v2v.rate_hz, 0)} / {_num(v2v.loss_prob, 2)}"),
        ("control step s", _num(world.dt_s, 3)),
        ("Kalman jerk PSD", _num(meta.kalman.jerk_psd, 2)),
        ("threshold method", th.method),
        ("target FP % / persistence", f"{_opt(th.target_fp_pct)} / "
                                      f"{th.persistence_steps} steps"),
    ]
    for name in ("paper", "trusted"):
        a = bundle.adaptive(name)
        allowance = ("no manoeuvre allowance" if a is None or a.jerk_lag_s == 0
                     or a.allowance_max_mps2 == 0 else
                     f"manoeuvre allowance with a {a.jerk_lag_s:g} s filter lag beyond the "
                     f"{a.jerk_reference_pct:g}th percentile of the training jerk, at most "
                     f"{a.allowance_max_mps2:g} m/s^2")
        rows.append((f"{name} thresholds", "fixed" if a is None else (
            f"adapt: noise scale up to x{a.max_scale:g}, {allowance}")))
    for name, spec in meta.models.items():
        read = bundle.models[name].inputs_read
        reads = (f"{len(spec.features)} inputs" if len(read) == len(spec.features) else
                 f"{len(spec.features)} inputs, reads {len(read)} "
                 f"({', '.join(spec.features[i] for i in read)})")
        desc = f"{reads}, hidden {spec.hidden}, {spec.activation}, target {spec.target}"
        if spec.same_as is not None:
            desc += f" (same as {spec.same_as})"
        rows.append((f"model {name}", desc))
    rows.append(("made with", ", ".join(f"{k} {v}" for k, v in meta.versions.items()) or "-"))
    for k, v in rows:
        head.add_row(k, v)
    console.print(head)
    console.print(_env_table(meta, "per environment: test MAE and thresholds"))
    return 0
