"""Recorded preceding-vehicle traces: CSV files and the two real data sets.

Every loader returns the same :class:`~raccon.world.leader.LeaderTrajectory` as the embedded
generator, so a recorded leader can replace a generated one anywhere. A trace is resampled to
``dt_s`` by linear interpolation, its time starts at 0 and its position is the trapezoidal
integral of the speed (``position_m[0] == 0``).

Sources (see ``shared/data/real/SOURCES.md``):

* ``carma/data{RUN}.csv``: FHWA CARMA platooning runs at 10 Hz. Speed comes from
  ``{vehicle}_avg_speed_driven_wheels``: it exists for every vehicle of every run, resolves
  0.009 m/s and misses only isolated samples. ``{vehicle}_GPS_speed`` is quantised to 1 mph
  (0.447 m/s) and is empty for the leader of run 9 and for ``follower4`` in every run, so it is
  not used. Rows are logged slightly out of order in runs 5, 6 and 9 (a row appears a few
  rows, up to tens of seconds, early); sorting by ``Time`` restores a regular 0.1 s grid.
  Acceleration is the vehicle-bus signal ``{vehicle}_acceleration`` (quantised to about
  0.1 m/s^2, unbiased against the derivative of the wheel speed).
* ``ngsim-i80/ngsim_i80_platoons.npz``: NGSIM I-80 platoons at 10 Hz, ``lane{i}_v`` and
  ``lane{i}_a`` shaped (5, T); row 4 heads the platoon and row j follows row j + 1. The NGSIM
  acceleration is noisy and clipped at +-3.41 m/s^2.

A trace spec (:func:`parse_lead_trace`) is a CSV path, ``carma:RUN[:VEHICLE]`` or
``ngsim:LANE[:ROW]``.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path
from typing import Literal

import numpy as np

from raccon.world.leader import LeaderTrajectory

AccelSource = Literal["recorded", "speed"]

CARMA_VEHICLES: tuple[str, ...] = ("leader", "follower1", "follower2", "follower3", "follower4")
CARMA_DT_S = 0.1
NGSIM_DT_S = 0.1
NGSIM_FILE = "ngsim_i80_platoons.npz"
NGSIM_ROWS = 5
NGSIM_LEAD_ROW = 4

NEGATIVE_SPEED_TOL_MPS = 0.5
"""Speeds in (-0.5, 0) m/s are sensor noise around standstill and are clipped to 0."""

ACCEL_SMOOTHING_S = 0.5
"""Width of the moving average applied to an acceleration derived from speed (s)."""

MAX_GAP_S = 1.0
"""Longest run of missing samples (s) that the CARMA loader fills by interpolation."""


# --------------------------------------------------------------------------- shared helpers


def _check_dt(dt_s: float) -> None:
    if not (math.isfinite(dt_s) and 0.0 < dt_s <= 1.0):
        raise ValueError(f"dt_s must be in (0, 1] s, got {dt_s!r}")


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` samples (forced odd), same length as ``x``.

    At the ends the window is truncated and the mean is taken over the samples it holds, so a
    constant or a linear ramp passes through unchanged away from, and a constant also at, the
    ends.
    """
    window = max(1, int(window))
    if window % 2 == 0:
        window += 1
    if window == 1 or x.size < 2:
        return np.asarray(x, dtype=float).copy()
    kernel = np.ones(window)
    num = np.convolve(x, kernel, mode="same")
    den = np.convolve(np.ones(x.size), kernel, mode="same")
    return np.asarray(num / den, dtype=float)


def accel_from_speed(
    time_s: np.ndarray, speed_mps: np.ndarray, dt_s: float, smoothing_s: float = ACCEL_SMOOTHING_S
) -> np.ndarray:
    """Acceleration (m/s^2) on the grid ``k * dt_s`` derived from recorded speed samples.

    Central differences (``numpy.gradient``, which allows uneven sampling) on the recorded
    samples, linear interpolation onto the grid, then a centred moving average of
    ``smoothing_s`` seconds to damp the noise that differencing amplifies.
    """
    raw = np.gradient(speed_mps, time_s)
    grid_s = _grid(float(time_s[-1] - time_s[0]), dt_s)
    on_grid = np.interp(grid_s, time_s - time_s[0], raw)
    return moving_average(on_grid, int(round(smoothing_s / dt_s)))


def _grid(duration_s: float, dt_s: float) -> np.ndarray:
    n = int(math.floor(duration_s / dt_s + 1e-9)) + 1
    return np.arange(n) * dt_s


def _clip_speed(speed_mps: np.ndarray, time_s: np.ndarray, what: str) -> np.ndarray:
    bad = np.flatnonzero(speed_mps <= -NEGATIVE_SPEED_TOL_MPS)
    if bad.size:
        k = int(bad[0])
        raise ValueError(
            f"{what}: negative speed {speed_mps[k]:.3f} m/s at t = {time_s[k]:.3f} s "
            f"(sample {k}); only noise above -{NEGATIVE_SPEED_TOL_MPS} m/s is clipped to 0"
        )
    return np.maximum(speed_mps, 0.0)


def _build(
    time_s: np.ndarray,
    speed_mps: np.ndarray,
    accel_mps2: np.ndarray | None,
    dt_s: float,
    source: str,
) -> LeaderTrajectory:
    """Resample validated samples (time strictly increasing, finite) to ``k * dt_s``."""
    t = time_s - time_s[0]
    grid_s = _grid(float(t[-1]), dt_s)
    if grid_s.size < 2:
        raise ValueError(
            f"{source}: trace lasts {t[-1]:.4f} s, shorter than one step dt_s = {dt_s} s"
        )
    speed = np.maximum(np.interp(grid_s, t, speed_mps), 0.0)
    if accel_mps2 is None:
        accel = accel_from_speed(t, speed_mps, dt_s)
    else:
        accel = np.interp(grid_s, t, accel_mps2)
    position = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt_s)))
    return LeaderTrajectory(dt_s, speed, accel, position, source=source)


def _fill_gaps(x: np.ndarray, dt_s: float, max_gap_s: float, what: str) -> np.ndarray:
    """Fill runs of NaN up to ``max_gap_s`` by linear interpolation (ends: nearest value)."""
    missing = ~np.isfinite(x)
    if not missing.any():
        return x
    if missing.all():
        raise ValueError(f"{what}: no finite sample at all")
    longest = _longest_run(missing)
    if longest * dt_s > max_gap_s + 1e-9:
        raise ValueError(
            f"{what}: a gap of {longest * dt_s:.1f} s of missing samples, longer than "
            f"{max_gap_s} s that interpolation may bridge"
        )
    k = np.arange(x.size)
    out = x.copy()
    out[missing] = np.interp(k[missing], k[~missing], x[~missing])
    return out


def _longest_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    padded = np.concatenate(([0], mask.astype(np.int8), [0]))
    edges = np.flatnonzero(np.diff(padded))
    return int(np.max(edges[1::2] - edges[::2]))


# --------------------------------------------------------------------------- CSV traces


def _parse_float(text: str, path: Path, line: int, column: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ValueError(
            f"{path}: line {line}, column {column!r}: {text!r} is not a number"
        ) from None


def load_csv_trace(path: str | Path, dt_s: float = 0.01) -> LeaderTrajectory:
    """Load a recorded preceding-vehicle trace from a CSV file.

    Parameters
    ----------
    path
        CSV with a header row holding ``time_s`` (s) and ``speed_mps`` (m/s) and optionally
        ``accel_mps2`` (m/s^2); other columns are ignored.
    dt_s
        Step (s) of the returned trajectory, in (0, 1].

    Returns
    -------
    LeaderTrajectory
        Speed (and the given acceleration) linearly interpolated onto ``k * dt_s`` with time
        starting at 0; position integrated from speed. Without an ``accel_mps2`` column the
        acceleration is derived from speed by central differences followed by a 0.5 s centred
        moving average (:func:`accel_from_speed`). ``source`` is ``csv:{path}``.

    Raises
    ------
    ValueError
        Missing file or column, a value that is not a finite number, time not strictly
        increasing, speed below -0.5 m/s (smaller negative noise is clipped to 0), fewer than
        two rows. The message names the file and the offending line or column.
    """
    _check_dt(dt_s)
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"trace file {path} does not exist")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{path}: empty file, expected a header 'time_s,speed_mps'")
        names = [h.strip() for h in header]
        for required in ("time_s", "speed_mps"):
            if required not in names:
                raise ValueError(
                    f"{path}: missing column {required!r} (header: {','.join(names)}); "
                    "expected 'time_s,speed_mps' and optionally 'accel_mps2'"
                )
        wanted = ["time_s", "speed_mps"] + (["accel_mps2"] if "accel_mps2" in names else [])
        idx = {name: names.index(name) for name in wanted}
        columns: dict[str, list[float]] = {name: [] for name in wanted}
        lines: list[int] = []
        for line, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            lines.append(line)
            for name in wanted:
                cell = row[idx[name]].strip() if idx[name] < len(row) else ""
                value = _parse_float(cell, path, line, name)
                if not math.isfinite(value):
                    raise ValueError(
                        f"{path}: line {line}, column {name!r}: value {cell!r} is not finite"
                    )
                columns[name].append(value)
    time_s = np.asarray(columns["time_s"], dtype=float)
    if time_s.size < 2:
        raise ValueError(f"{path}: {time_s.size} data row(s), at least 2 are needed")
    steps = np.diff(time_s)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(
            f"{path}: time_s must be strictly increasing, but line {lines[k + 1]} has "
            f"{time_s[k + 1]!r} after {time_s[k]!r}"
        )
    speed = _clip_speed(np.asarray(columns["speed_mps"], dtype=float), time_s, str(path))
    accel = np.asarray(columns["accel_mps2"], dtype=float) if "accel_mps2" in columns else None
    return _build(time_s, speed, accel, dt_s, source=f"csv:{path}")


# --------------------------------------------------------------------------- CARMA


def carma_runs(real_dir: str | Path) -> list[int]:
    """Run numbers of the CARMA files ``real_dir/carma/data{RUN}.csv``, sorted."""
    carma_dir = Path(real_dir) / "carma"
    runs = []
    for f in carma_dir.glob("data*.csv"):
        m = re.fullmatch(r"data(\d+)\.csv", f.name)
        if m:
            runs.append(int(m.group(1)))
    return sorted(runs)


def _read_columns(path: Path, wanted: list[str]) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV; empty or non-numeric cells become NaN."""
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        missing = [w for w in wanted if w not in header]
        if missing:
            raise ValueError(f"{path}: missing column(s) {', '.join(map(repr, missing))}")
        idx = [header.index(w) for w in wanted]
        rows: list[list[float]] = []
        for row in reader:
            if not row:
                continue
            values = []
            for i in idx:
                try:
                    values.append(float(row[i]))
                except (ValueError, IndexError):
                    values.append(math.nan)
            rows.append(values)
    data = np.asarray(rows, dtype=float).reshape(-1, len(wanted))
    return {w: data[:, j] for j, w in enumerate(wanted)}


def load_carma(
    real_dir: str | Path,
    run: int,
    vehicle: str = "leader",
    dt_s: float = 0.01,
    accel_source: AccelSource = "recorded",
) -> LeaderTrajectory:
    """Load one vehicle of one CARMA run as a trajectory.

    Parameters
    ----------
    real_dir
        The real-data folder holding ``carma/data{run}.csv``.
    run
        CARMA run number (5, 6, 9, 10, 12, 13 in the shipped set).
    vehicle
        ``leader`` or ``follower1`` .. ``follower4``.
    dt_s
        Step (s) of the returned trajectory; 0.1 keeps the recorded samples.
    accel_source
        ``recorded``: the vehicle-bus acceleration; ``speed``: derived from the wheel speed as
        in :func:`accel_from_speed`.

    Returns
    -------
    LeaderTrajectory
        Rows sorted by ``Time`` (they are logged slightly out of order in some runs), wheel
        speed (m/s) with isolated missing samples (at most 1 s) interpolated, time from 0.
        ``source`` is ``carma:{run}:{vehicle}``.
    """
    _check_dt(dt_s)
    if vehicle not in CARMA_VEHICLES:
        raise ValueError(
            f"unknown CARMA vehicle {vehicle!r}; expected one of: {', '.join(CARMA_VEHICLES)}"
        )
    path = Path(real_dir) / "carma" / f"data{run}.csv"
    if not path.is_file():
        available = carma_runs(real_dir)
        hint = (
            f"available runs: {', '.join(map(str, available))}"
            if available
            else f"no CARMA files in {Path(real_dir) / 'carma'}"
        )
        raise ValueError(f"unknown CARMA run {run!r}: {path} does not exist ({hint})")
    speed_col = f"{vehicle}_avg_speed_driven_wheels"
    accel_col = f"{vehicle}_acceleration"
    cols = _read_columns(path, ["Time", speed_col, accel_col])
    time_s = cols["Time"]
    keep = np.isfinite(time_s)
    order = np.argsort(time_s[keep], kind="stable")
    time_s = time_s[keep][order]
    speed = cols[speed_col][keep][order]
    accel = cols[accel_col][keep][order]
    unique = np.concatenate(([True], np.diff(time_s) > 1e-9))
    time_s, speed, accel = time_s[unique], speed[unique], accel[unique]
    if time_s.size < 2:
        raise ValueError(f"{path}: fewer than 2 rows with a finite Time")
    what = f"carma:{run}:{vehicle}"
    speed = _fill_gaps(speed, CARMA_DT_S, MAX_GAP_S, f"{what} {speed_col}")
    speed = _clip_speed(speed, time_s, what)
    recorded: np.ndarray | None = None
    if accel_source == "recorded":
        recorded = _fill_gaps(accel, CARMA_DT_S, MAX_GAP_S, f"{what} {accel_col}")
    elif accel_source != "speed":
        raise ValueError(f"accel_source must be 'recorded' or 'speed', got {accel_source!r}")
    return _build(time_s, speed, recorded, dt_s, source=what)


# --------------------------------------------------------------------------- NGSIM


def _ngsim_file(real_dir: str | Path) -> Path:
    path = Path(real_dir) / "ngsim-i80" / NGSIM_FILE
    if not path.is_file():
        raise ValueError(f"NGSIM file {path} does not exist")
    return path


def ngsim_lanes(real_dir: str | Path) -> list[int]:
    """Lane numbers with a platoon in the NGSIM file, sorted."""
    with np.load(_ngsim_file(real_dir)) as z:
        lanes = [int(m.group(1)) for k in z.files if (m := re.fullmatch(r"lane(\d+)_v", k))]
    return sorted(lanes)


def load_ngsim(
    real_dir: str | Path,
    lane: int,
    row: int = NGSIM_LEAD_ROW,
    dt_s: float = 0.01,
    accel_source: AccelSource = "recorded",
) -> LeaderTrajectory:
    """Load one vehicle of an NGSIM I-80 platoon as a trajectory.

    Parameters
    ----------
    real_dir
        The real-data folder holding ``ngsim-i80/ngsim_i80_platoons.npz``.
    lane
        Lane number (1..4 in the shipped file).
    row
        Vehicle row 0..4; row 4 heads the platoon, row j follows row j + 1.
    dt_s
        Step (s) of the returned trajectory; 0.1 keeps the recorded samples.
    accel_source
        ``recorded``: NGSIM ``v_Acc`` (noisy, clipped at +-3.41 m/s^2); ``speed``: derived from
        the speed as in :func:`accel_from_speed`.

    Returns
    -------
    LeaderTrajectory
        ``source`` is ``ngsim:{lane}:{row}``.
    """
    _check_dt(dt_s)
    if isinstance(row, bool) or not isinstance(row, int | np.integer) or not (
        0 <= row < NGSIM_ROWS
    ):
        raise ValueError(
            f"NGSIM row must be an integer in 0..{NGSIM_ROWS - 1} "
            f"(row {NGSIM_LEAD_ROW} heads the platoon), got {row!r}"
        )
    path = _ngsim_file(real_dir)
    with np.load(path) as z:
        key_v, key_a = f"lane{lane}_v", f"lane{lane}_a"
        if key_v not in z.files or key_a not in z.files:
            lanes = sorted(
                int(m.group(1)) for k in z.files if (m := re.fullmatch(r"lane(\d+)_v", k))
            )
            raise ValueError(
                f"unknown NGSIM lane {lane!r} in {path}; available lanes: "
                f"{', '.join(map(str, lanes))}"
            )
        speed_all = np.asarray(z[key_v], dtype=float)
        accel_all = np.asarray(z[key_a], dtype=float)
    if speed_all.ndim != 2 or row >= speed_all.shape[0]:
        raise ValueError(f"{path}: {key_v} has shape {speed_all.shape}, no row {row}")
    speed = speed_all[row]
    accel = accel_all[row]
    what = f"ngsim:{lane}:{row}"
    if not (np.all(np.isfinite(speed)) and np.all(np.isfinite(accel))):
        raise ValueError(f"{what}: non-finite speed or acceleration samples")
    time_s = np.arange(speed.size) * NGSIM_DT_S
    speed = _clip_speed(speed, time_s, what)
    if accel_source not in ("recorded", "speed"):
        raise ValueError(f"accel_source must be 'recorded' or 'speed', got {accel_source!r}")
    return _build(time_s, speed, accel if accel_source == "recorded" else None, dt_s, what)


# --------------------------------------------------------------------------- specs and sets


def _int_field(text: str, spec: str, field: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"trace spec {spec!r}: {field} {text!r} is not an integer") from None


def parse_lead_trace(spec: str, real_dir: Path | None, dt_s: float = 0.01) -> LeaderTrajectory:
    """Load the preceding vehicle's trace named by ``spec``.

    Parameters
    ----------
    spec
        A CSV path (see :func:`load_csv_trace`), ``carma:RUN[:VEHICLE]`` (vehicle defaults to
        ``leader``) or ``ngsim:LANE[:ROW]`` (row defaults to 4, the platoon head).
    real_dir
        The real-data folder; needed for the ``carma:`` and ``ngsim:`` forms.
    dt_s
        Step (s) of the returned trajectory.
    """
    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    if kind in ("carma", "ngsim"):
        if real_dir is None:
            raise ValueError(
                f"trace spec {spec!r} reads the real data sets: pass --real DIR "
                "(the folder holding carma/ and ngsim-i80/)"
            )
        parts = rest.split(":") if rest else []
        if not 1 <= len(parts) <= 2 or not parts[0]:
            form = "carma:RUN[:VEHICLE]" if kind == "carma" else "ngsim:LANE[:ROW]"
            raise ValueError(f"trace spec {spec!r}: expected {form}")
        if kind == "carma":
            run = _int_field(parts[0], spec, "run")
            vehicle = parts[1] if len(parts) == 2 else "leader"
            return load_carma(real_dir, run, vehicle, dt_s=dt_s)
        lane = _int_field(parts[0], spec, "lane")
        row = _int_field(parts[1], spec, "row") if len(parts) == 2 else NGSIM_LEAD_ROW
        return load_ngsim(real_dir, lane, row, dt_s=dt_s)
    if not spec:
        raise ValueError("empty trace spec; expected a CSV path, carma:RUN or ngsim:LANE")
    return load_csv_trace(spec, dt_s=dt_s)


def list_real_leaders(
    real_dir: str | Path,
    dt_s: float = 0.01,
    include_preceding: bool = False,
    accel_source: AccelSource = "recorded",
) -> list[tuple[str, LeaderTrajectory]]:
    """All real traces usable as a preceding vehicle, as ``(source, trajectory)`` pairs.

    By default each CARMA run's ``leader`` and each NGSIM lane's platoon head (row 4). With
    ``include_preceding`` also every other vehicle that precedes a follower: CARMA
    ``follower1``..``follower3`` (automated ACC/CACC driving, not human) and NGSIM rows 1..3.
    The cut-in pair of SOURCES.md (lane 2, 419 follows 402) only disqualifies 402 as the
    *preceding vehicle of that pair*; 402 is lane 2's head and stays as a leader.
    ``dt_s`` and ``accel_source`` are passed to :func:`load_carma` and :func:`load_ngsim`.

    Raises
    ------
    ValueError
        ``real_dir`` does not exist or holds neither CARMA runs nor the NGSIM file.
    """
    real_dir = Path(real_dir)
    if not real_dir.is_dir():
        raise ValueError(f"real data folder {real_dir} does not exist")
    out: list[tuple[str, LeaderTrajectory]] = []
    carma_vehicles = CARMA_VEHICLES[:4] if include_preceding else CARMA_VEHICLES[:1]
    for run in carma_runs(real_dir):
        for vehicle in carma_vehicles:
            traj = load_carma(real_dir, run, vehicle, dt_s=dt_s, accel_source=accel_source)
            out.append((traj.source, traj))
    if (real_dir / "ngsim-i80" / NGSIM_FILE).is_file():
        rows = range(NGSIM_LEAD_ROW, 0, -1) if include_preceding else [NGSIM_LEAD_ROW]
        for lane in ngsim_lanes(real_dir):
            for row in rows:
                traj = load_ngsim(real_dir, lane, row, dt_s=dt_s, accel_source=accel_source)
                out.append((traj.source, traj))
    if not out:
        raise ValueError(
            f"no real traces in {real_dir}: expected carma/data*.csv or "
            f"ngsim-i80/{NGSIM_FILE}"
        )
    return out
