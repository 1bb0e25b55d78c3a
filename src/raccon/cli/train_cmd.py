"""``raccon train`` and ``raccon model``: training and bundle inspection (registered on import)."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from raccon.cli import app, console, progress_bar

model_app = typer.Typer(no_args_is_help=True, help="Inspect model bundles.")
app.add_typer(model_app, name="model")


def _num(x: Any, nd: int = 3) -> str:
    return f"{x:.{nd}f}" if isinstance(x, int | float) else "-"


def _env_table(meta: dict[str, Any], title: str) -> Table:
    """Per environment: test MAE and threshold of each predictor (m/s^2)."""
    per_env = meta.get("thresholds", {}).get("per_env", {})
    mae = meta.get("metrics", {}).get("mae_test", {})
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


def _load(directory: Path) -> Any:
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
    epochs: Annotated[int, typer.Option("--epochs", min=1)] = 30,
    hidden: Annotated[int, typer.Option("--hidden", min=1, help="hidden tanh units")] = 32,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    target: Annotated[str, typer.Option(
        "--target", help="default (paper: a_E^C, trusted: a_P), comp_accel or v2v_accel")
    ] = "default",
) -> int:
    """Train the paper and trusted Predictors and write a model bundle."""
    from raccon.training.train import train_bundle

    with progress_bar("train") as update:
        path = train_bundle(data, out, epochs=epochs, hidden=hidden, seed=seed,
                            target=target, progress=update)
    bundle = _load(path)
    th = bundle.meta["thresholds"]
    console.print(_env_table(bundle.meta, f"test MAE and thresholds ({th['method']}, "
                                          f"FP <= {th['target_fp_pct']} % of messages, "
                                          f"{th['persistence_steps']} steps)"))
    console.print(f"model {bundle.version} -> {path}")
    return 0


@model_app.command("info")
def model_info(
    directory: Annotated[Path, typer.Argument(help="model bundle directory", metavar="DIR")],
) -> int:
    """Print a bundle's version, data, world, thresholds, metrics and library versions."""
    bundle = _load(directory)  # BundleError -> exit 2 with its message
    meta = bundle.meta
    data = meta.get("data", {})
    world = meta.get("world", {})
    sensors, vehicle, v2v = (world.get(k, {}) for k in ("sensors", "vehicle", "v2v"))
    th = meta.get("thresholds", {})
    head = Table(title=f"model bundle {bundle.path}", show_header=False)
    head.add_column("field")
    head.add_column("value")
    rows = [
        ("model version", bundle.version),
        ("created (UTC)", str(meta.get("created_utc", "-"))),
        ("default predictor", str(meta.get("default_predictor"))),
        ("data set hash", str(data.get("manifest_sha256", "-"))),
        ("data seed / minutes", f"{data.get('seed', '-')} / {data.get('minutes', '-')}"),
        ("actuator lag s", _num(vehicle.get("lag_s"), 2)),
        ("radar noise gap m / speed m/s", f"{_num(sensors.get('gap_noise_m'))} / "
                                          f"{_num(sensors.get('speed_noise_mps'))} "
                                          f"({sensors.get('noise', '-')})"),
        ("radar Hz normal / max", f"{_num(sensors.get('radar_hz'), 0)} / "
                                  f"{_num(sensors.get('radar_max_hz'), 0)}"),
        ("V2V Hz / loss", f"{_num(v2v.get('rate_hz'), 0)} / {_num(v2v.get('loss_prob'), 2)}"),
        ("control step s", _num(world.get("dt_s"), 3)),
        ("Kalman jerk PSD", _num(meta.get("kalman", {}).get("jerk_psd"), 2)),
        ("threshold method", str(th.get("method", "-"))),
        ("target FP % / persistence", f"{th.get('target_fp_pct', '-')} / "
                                      f"{th.get('persistence_steps', '-')} steps"),
    ]
    for name, spec in meta.get("models", {}).items():
        desc = (f"{len(spec.get('features', []))} inputs, hidden {spec.get('hidden')}, "
                f"{spec.get('activation')}, target {spec.get('target', 'comp_accel')}")
        if "same_as" in spec:
            desc += f" (same as {spec['same_as']})"
        rows.append((f"model {name}", desc))
    versions = meta.get("versions", {})
    rows.append(("made with", ", ".join(f"{k} {v}" for k, v in versions.items()) or "-"))
    for k, v in rows:
        head.add_row(k, v)
    console.print(head)
    console.print(_env_table(meta, "per environment: test MAE and thresholds"))
    return 0
