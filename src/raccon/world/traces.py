"""Recorded preceding-vehicle traces: CSV files and the two real data sets.

Every loader returns the same :class:`~raccon.world.leader.LeaderTrajectory` as the embedded
generator, so a recorded leader can replace a generated one anywhere. A trace is resampled to
``dt_s`` by linear interpolation, its time starts at 0 and its position is the trapezoidal
integral of the speed (``position_m[0] == 0``).

Sources (see ``shared/data/real/SOURCES.md`` and ``raccon/data/real/SOURCES.md``):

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

Both sets are read either from a folder with the full sets (``--real DIR``) or, without one,
from the compact subset packaged in ``raccon/data/real`` (derived from the full sets by
``tools/make_real_subsets.py``; provenance and citations in its ``SOURCES.md``). The subset
keeps the columns used here losslessly, so both sources decode into the same records
(:class:`CarmaRun`, :class:`NgsimPlatoon`, through :class:`RealData`) and every loader below
returns the same trajectory from either.

A trace spec (:func:`parse_lead_trace`) is a CSV path, ``carma:RUN[:VEHICLE]`` or
``ngsim:LANE[:ROW]``.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import re
import zipfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np

from raccon.world.leader import MAX_DURATION_S, LeaderTrajectory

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

MAX_TRACE_S = MAX_DURATION_S
"""Longest trace (s) a loader accepts: 24 h, the longest drive raccon simulates."""

MAX_TRACE_SAMPLES = 10_000_000
"""Most samples a trace may hold, as recorded (CSV data rows) and once resampled to ``dt_s``
(24 h at the default 0.01 s is 8.64 million): three float64 arrays of this length take
240 MB, and a two-row CSV spanning 1e9 s must fail here rather than allocate 745 GiB."""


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


def _grid(duration_s: float, dt_s: float, what: str = "trace") -> np.ndarray:
    """``k * dt_s`` for k = 0 .. duration_s / dt_s; refuses traces beyond 24 h (or beyond
    :data:`MAX_TRACE_SAMPLES` samples) instead of allocating them."""
    if not duration_s <= MAX_TRACE_S:
        raise ValueError(
            f"{what}: the trace lasts {float(duration_s):g} s; at most {MAX_TRACE_S:g} s "
            "(24 h) is supported"
        )
    n = int(math.floor(duration_s / dt_s + 1e-9)) + 1
    if n > MAX_TRACE_SAMPLES:
        raise ValueError(
            f"{what}: {float(duration_s):g} s at dt_s = {dt_s:g} s would be {n} samples; at "
            f"most {MAX_TRACE_SAMPLES} are supported (use a larger dt_s or a shorter trace)"
        )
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
    grid_s = _grid(float(t[-1]), dt_s, source)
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


def _csv_rows(path: Path) -> Iterator[list[str]]:
    """The rows of a CSV file read as UTF-8 (a byte-order mark, as spreadsheet programs
    write, is dropped); undecodable bytes and malformed CSV raise ``ValueError`` naming the
    file."""
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            yield from csv.reader(fh)
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path}: not UTF-8 text ({err.reason} at byte {err.start}); save it as UTF-8 CSV"
        ) from None
    except csv.Error as err:
        raise ValueError(f"{path}: not a readable CSV file: {err}") from None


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
    reader = _csv_rows(path)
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
        if len(lines) >= MAX_TRACE_SAMPLES:
            raise ValueError(
                f"{path}: more than {MAX_TRACE_SAMPLES} data rows (line {line}); at most "
                f"{MAX_TRACE_SAMPLES} samples are supported"
            )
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
            f"{float(time_s[k + 1])!r} after {float(time_s[k])!r}"
        )
    speed = _clip_speed(np.asarray(columns["speed_mps"], dtype=float), time_s, str(path))
    accel = np.asarray(columns["accel_mps2"], dtype=float) if "accel_mps2" in columns else None
    return _build(time_s, speed, accel, dt_s, source=f"csv:{path}")


# --------------------------------------------------------------------------- real data sets
#
# One loader for both sources: a folder with the full sets (``--real DIR``) and the subset
# packaged in ``raccon/data/real``. Each source is decoded into the same in-memory records,
# :class:`CarmaRun` and :class:`NgsimPlatoon`; everything downstream (gap filling, clipping,
# resampling in :func:`load_carma` and :func:`load_ngsim`) runs on those records alone, so a
# trace, and every statistic computed from it, does not depend on which source it came from.

REAL_SUBSET_PACKAGE = "raccon.data"
REAL_SUBSET_FOLDER = "real"
CARMA_SUBSET_FILE = "carma_subset.npz"
NGSIM_SUBSET_FILE = "ngsim_i80_subset.npz"
REAL_SUBSET_FILES: tuple[str, ...] = (CARMA_SUBSET_FILE, NGSIM_SUBSET_FILE)
REAL_SUBSET_FORMAT = 1
"""Layout version of the packaged subset (stored in each file's ``provenance``)."""

NGSIM_EXCLUDED_PAIRS: tuple[tuple[int, int, int], ...] = ((2, 419, 402),)
"""``(lane, follower id, preceding id)`` pairs left out (SOURCES.md): in lane 2, 419 follows
402 fails the d(gap)/dt = v_lead - v_follow check (a cut-in). Their gap is NaN from every
source; both vehicles' own trajectories stay (402 heads lane 2, 419 precedes 432)."""

_CARMA_FIELDS: tuple[tuple[str, str], ...] = (
    ("speed_mps", "avg_speed_driven_wheels"),
    ("accel_mps2", "acceleration"),
    ("radar1_m", "radar1"),
)
_NGSIM_FIELDS: tuple[tuple[str, str], ...] = (
    ("speed_mps", "v"),
    ("accel_mps2", "a"),
    ("spacing_m", "spacing"),
)


@dataclass(frozen=True, eq=False)
class CarmaRun:
    """The columns of one CARMA run that the project uses, rows sorted by time.

    ``time_s`` (T,) is strictly increasing and finite: rows without a finite ``Time`` are
    dropped, the rest sorted by ``Time`` (stable) and a repeated time keeps its first row.
    ``speed_mps`` (``{vehicle}_avg_speed_driven_wheels``), ``accel_mps2``
    (``{vehicle}_acceleration``) and ``radar1_m`` (``{vehicle}_radar1``, the range of radar
    track 1: usually, not always, the vehicle ahead; 0 when there is no track) are (5, T), one
    row per vehicle in :data:`CARMA_VEHICLES` order, NaN where a cell is empty. Arrays are
    float64 and read-only.
    """

    run: int
    time_s: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    radar1_m: np.ndarray


@dataclass(frozen=True, eq=False)
class NgsimPlatoon:
    """One NGSIM I-80 platoon: five vehicles of one lane at 10 Hz (time implicit).

    ``speed_mps``, ``accel_mps2`` and ``spacing_m`` are (5, T): row 4 heads the platoon and
    row j follows row j + 1; ``spacing_m[j]`` is row j's front-to-front gap to row j + 1
    (row 4: to the vehicle ahead of the platoon, 0 when there is none), NaN for the pairs of
    :data:`NGSIM_EXCLUDED_PAIRS`. ``vehicle_ids`` (5,) are NGSIM vehicle ids and ``frames``
    (2,) the first and last frame. Arrays are read-only.
    """

    lane: int
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    spacing_m: np.ndarray
    vehicle_ids: np.ndarray
    frames: np.ndarray


def _frozen(x: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    out: np.ndarray = np.array(x, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def _read_columns(path: Path, wanted: list[str]) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV; empty or non-numeric cells become NaN."""
    reader = _csv_rows(path)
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


def read_carma_csv(path: str | Path, run: int) -> CarmaRun:
    """Decode one CARMA file of the full set (``carma/data{RUN}.csv``) into a :class:`CarmaRun`."""
    path = Path(path)
    wanted = ["Time"] + [f"{v}_{col}" for _, col in _CARMA_FIELDS for v in CARMA_VEHICLES]
    cols = _read_columns(path, wanted)
    time_s = cols["Time"]
    keep = np.flatnonzero(np.isfinite(time_s))
    rows = keep[np.argsort(time_s[keep], kind="stable")]
    time_s = time_s[rows]
    unique = np.concatenate(([True], np.diff(time_s) > 1e-9))
    rows, time_s = rows[unique], time_s[unique]
    if time_s.size < 2:
        raise ValueError(f"{path}: fewer than 2 rows with a finite Time")
    fields = {
        name: _frozen(np.stack([cols[f"{v}_{col}"][rows] for v in CARMA_VEHICLES]))
        for name, col in _CARMA_FIELDS
    }
    return CarmaRun(run=run, time_s=_frozen(time_s), **fields)


def _lanes_in(keys: list[str], suffix: str) -> list[int]:
    pattern = re.compile(rf"lane(\d+)_{re.escape(suffix)}")
    return sorted(int(m.group(1)) for k in keys if (m := pattern.fullmatch(k)))


def _platoon(
    what: str, lane: int, arrays: dict[str, np.ndarray], ids: np.ndarray, frames: np.ndarray
) -> NgsimPlatoon:
    shape = arrays["speed_mps"].shape
    for name, a in arrays.items():
        if a.ndim != 2 or a.shape != shape or a.shape[0] != NGSIM_ROWS:
            raise ValueError(
                f"{what}: lane {lane} {name} has shape {a.shape}, expected ({NGSIM_ROWS}, T) "
                "like the other arrays"
            )
    if ids.shape != (NGSIM_ROWS,):
        raise ValueError(f"{what}: lane {lane} vehicle ids have shape {ids.shape}")
    spacing = np.array(arrays["spacing_m"], dtype=float)
    for ex_lane, follower, leader in NGSIM_EXCLUDED_PAIRS:
        if ex_lane != lane:
            continue
        for j in range(NGSIM_ROWS - 1):
            if int(ids[j]) == follower and int(ids[j + 1]) == leader:
                spacing[j] = math.nan
    return NgsimPlatoon(
        lane=lane,
        speed_mps=_frozen(arrays["speed_mps"]),
        accel_mps2=_frozen(arrays["accel_mps2"]),
        spacing_m=_frozen(spacing),
        vehicle_ids=_frozen(ids, np.int64),
        frames=_frozen(frames, np.int64),
    )


def read_ngsim_npz(path: str | Path) -> dict[int, NgsimPlatoon]:
    """Decode the NGSIM file of the full set (``ngsim_i80_platoons.npz``), by lane."""
    path = Path(path)
    try:
        return _read_ngsim_npz(path)
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, ValueError) as err:
        if isinstance(err, ValueError) and str(err).startswith(f"{path}:"):
            raise  # ours, already naming the file
        raise ValueError(
            f"{path}: not a readable NGSIM .npz file (expected the arrays lane{{i}}_v, "
            f"lane{{i}}_a, ... written by numpy.savez): {err}"
        ) from None


def _read_ngsim_npz(path: Path) -> dict[int, NgsimPlatoon]:
    out: dict[int, NgsimPlatoon] = {}
    with np.load(path) as z:
        for lane in _lanes_in(list(z.files), "v"):
            keys = [f"lane{lane}_{key}" for _, key in _NGSIM_FIELDS]
            keys += [f"lane{lane}_vehicle_ids", f"lane{lane}_frames"]
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise ValueError(f"{path}: missing array(s) {', '.join(missing)}")
            arrays = {
                name: np.asarray(z[f"lane{lane}_{key}"], dtype=float)
                for name, key in _NGSIM_FIELDS
            }
            out[lane] = _platoon(
                str(path), lane, arrays, z[f"lane{lane}_vehicle_ids"], z[f"lane{lane}_frames"]
            )
    return out


# --- the packaged subset: the same records, stored field by field (lossless float64)


def real_subset_arrays(data: RealData) -> dict[str, dict[str, np.ndarray]]:
    """The packaged subset's arrays for every record of ``data``, by file name.

    The encoder of the packaged layout (used by ``tools/make_real_subsets.py``, never at run
    time); its inverse is how :class:`RealData` reads the subset. ``carma_subset.npz`` holds
    ``vehicles`` and, per run, ``run{RUN}_{time_s,speed_mps,accel_mps2,radar1_m}``;
    ``ngsim_i80_subset.npz`` holds, per lane,
    ``lane{LANE}_{speed_mps,accel_mps2,spacing_m,vehicle_ids,frames}``.
    """
    carma: dict[str, np.ndarray] = {"vehicles": np.asarray(CARMA_VEHICLES)}
    for run in data.carma_runs():
        rec = data.carma(run)
        carma[f"run{run}_time_s"] = np.asarray(rec.time_s)
        for name, _ in _CARMA_FIELDS:
            carma[f"run{run}_{name}"] = np.asarray(getattr(rec, name))
    ngsim: dict[str, np.ndarray] = {}
    for lane in data.ngsim_lanes() if data.has_ngsim() else []:
        p = data.ngsim(lane)
        for name in ("speed_mps", "accel_mps2", "spacing_m", "vehicle_ids", "frames"):
            ngsim[f"lane{lane}_{name}"] = np.asarray(getattr(p, name))
    return {CARMA_SUBSET_FILE: carma, NGSIM_SUBSET_FILE: ngsim}


def _subset_file(name: str) -> dict[str, np.ndarray]:
    res = resources.files(REAL_SUBSET_PACKAGE) / REAL_SUBSET_FOLDER / name
    try:
        raw = res.read_bytes()
    except (FileNotFoundError, OSError):
        raise ValueError(
            f"the packaged real-data subset raccon/data/real/{name} is missing; reinstall "
            "raccon or pass --real DIR (the folder holding carma/ and ngsim-i80/)"
        ) from None
    with np.load(io.BytesIO(raw)) as z:
        return {k: z[k] for k in z.files}


def _subset_key(arrays: dict[str, np.ndarray], key: str, name: str) -> np.ndarray:
    if key not in arrays:
        raise ValueError(f"packaged real-data subset {name}: array {key!r} is missing")
    return arrays[key]


def _carma_from_subset(arrays: dict[str, np.ndarray]) -> dict[int, CarmaRun]:
    name = CARMA_SUBSET_FILE
    vehicles = tuple(str(v) for v in _subset_key(arrays, "vehicles", name))
    if vehicles != CARMA_VEHICLES:
        raise ValueError(f"packaged real-data subset {name}: vehicles {vehicles}")
    runs = sorted(
        int(m.group(1)) for k in arrays if (m := re.fullmatch(r"run(\d+)_time_s", k))
    )
    out: dict[int, CarmaRun] = {}
    for run in runs:
        time_s = _subset_key(arrays, f"run{run}_time_s", name)
        fields = {f: _frozen(_subset_key(arrays, f"run{run}_{f}", name)) for f, _ in _CARMA_FIELDS}
        for f, a in fields.items():
            if a.shape != (len(CARMA_VEHICLES), time_s.size):
                raise ValueError(f"packaged real-data subset {name}: run{run}_{f} is {a.shape}")
        out[run] = CarmaRun(run=run, time_s=_frozen(time_s), **fields)
    return out


def _ngsim_from_subset(arrays: dict[str, np.ndarray]) -> dict[int, NgsimPlatoon]:
    name = NGSIM_SUBSET_FILE
    out: dict[int, NgsimPlatoon] = {}
    for lane in _lanes_in(list(arrays), "speed_mps"):
        fields = {
            f: np.asarray(_subset_key(arrays, f"lane{lane}_{f}", name), dtype=float)
            for f, _ in _NGSIM_FIELDS
        }
        out[lane] = _platoon(
            f"packaged real-data subset {name}",
            lane,
            fields,
            _subset_key(arrays, f"lane{lane}_vehicle_ids", name),
            _subset_key(arrays, f"lane{lane}_frames", name),
        )
    return out


class RealData:
    """A source of the real data sets: a folder with the full sets, or the packaged subset.

    ``RealData(path)`` reads ``path/carma/data{RUN}.csv`` and
    ``path/ngsim-i80/ngsim_i80_platoons.npz``, each file once, when first needed;
    ``RealData()`` (or :func:`packaged_real_data`) reads the compact subset derived from them
    and shipped in ``raccon/data/real`` (its ``SOURCES.md`` gives the provenance). Both give
    the same :class:`CarmaRun` and :class:`NgsimPlatoon` records.
    """

    def __init__(self, root: str | Path | None = None) -> None:
        self.root = None if root is None else Path(root)
        self._carma: dict[int, CarmaRun] = {}
        self._ngsim: dict[int, NgsimPlatoon] | None = None
        self._subset_carma: dict[int, CarmaRun] | None = None

    @property
    def packaged(self) -> bool:
        """True for the packaged subset."""
        return self.root is None

    def describe(self) -> str:
        """Where the data come from, for reports."""
        if self.root is None:
            return (
                "the packaged subset raccon/data/real (derived from the FHWA CARMA and NGSIM "
                "I-80 sets; provenance in its SOURCES.md)"
            )
        return str(self.root)

    def _carma_dir(self) -> Path:
        assert self.root is not None
        return self.root / "carma"

    def _packaged_carma(self) -> dict[int, CarmaRun]:
        if self._subset_carma is None:
            self._subset_carma = _carma_from_subset(_subset_file(CARMA_SUBSET_FILE))
        return self._subset_carma

    def carma_runs(self) -> list[int]:
        """CARMA run numbers, sorted."""
        if self.root is None:
            return sorted(self._packaged_carma())
        runs = []
        for f in self._carma_dir().glob("data*.csv"):
            m = re.fullmatch(r"data(\d+)\.csv", f.name)
            if m:
                runs.append(int(m.group(1)))
        return sorted(runs)

    def carma(self, run: int) -> CarmaRun:
        """The record of one CARMA run."""
        if self.root is None:
            runs = self._packaged_carma()
            if run not in runs:
                raise ValueError(
                    f"unknown CARMA run {run!r} in the packaged subset (available runs: "
                    f"{', '.join(map(str, sorted(runs)))}); pass --real DIR for other runs"
                )
            return runs[run]
        if run not in self._carma:
            path = self._carma_dir() / f"data{run}.csv"
            if not path.is_file():
                available = self.carma_runs()
                hint = (
                    f"available runs: {', '.join(map(str, available))}"
                    if available
                    else f"no CARMA files in {self._carma_dir()}"
                )
                raise ValueError(f"unknown CARMA run {run!r}: {path} does not exist ({hint})")
            self._carma[run] = read_carma_csv(path, run)
        return self._carma[run]

    def _ngsim_file(self) -> Path:
        assert self.root is not None
        return self.root / "ngsim-i80" / NGSIM_FILE

    def has_ngsim(self) -> bool:
        """Whether the source holds the NGSIM platoons."""
        return self.root is None or self._ngsim_file().is_file()

    def _platoons(self) -> dict[int, NgsimPlatoon]:
        if self._ngsim is None:
            if self.root is None:
                self._ngsim = _ngsim_from_subset(_subset_file(NGSIM_SUBSET_FILE))
            else:
                path = self._ngsim_file()
                if not path.is_file():
                    raise ValueError(f"NGSIM file {path} does not exist")
                self._ngsim = read_ngsim_npz(path)
        return self._ngsim

    def ngsim_lanes(self) -> list[int]:
        """Lane numbers with a platoon, sorted."""
        return sorted(self._platoons())

    def ngsim(self, lane: int) -> NgsimPlatoon:
        """The platoon of one lane."""
        platoons = self._platoons()
        if lane not in platoons:
            where = "the packaged subset" if self.root is None else str(self._ngsim_file())
            raise ValueError(
                f"unknown NGSIM lane {lane!r} in {where}; available lanes: "
                f"{', '.join(map(str, sorted(platoons)))}"
            )
        return platoons[lane]


RealSource = str | Path | RealData | None
"""A folder with the full sets, a :class:`RealData`, or None for the packaged subset."""


@functools.cache
def packaged_real_data() -> RealData:
    """The packaged subset (one shared, lazily read instance)."""
    return RealData()


def open_real_data(source: RealSource = None) -> RealData:
    """``source`` as a :class:`RealData`; None is the packaged subset."""
    if isinstance(source, RealData):
        return source
    if source is None:
        return packaged_real_data()
    return RealData(source)


# --------------------------------------------------------------------------- CARMA


def carma_runs(real_dir: RealSource = None) -> list[int]:
    """Run numbers of the CARMA files ``real_dir/carma/data{RUN}.csv`` (or of the packaged
    subset when ``real_dir`` is None), sorted."""
    return open_real_data(real_dir).carma_runs()


def load_carma(
    real_dir: RealSource,
    run: int,
    vehicle: str = "leader",
    dt_s: float = 0.01,
    accel_source: AccelSource = "recorded",
) -> LeaderTrajectory:
    """Load one vehicle of one CARMA run as a trajectory.

    Parameters
    ----------
    real_dir
        The real-data folder holding ``carma/data{run}.csv``, a :class:`RealData`, or None for
        the packaged subset (same records, see :class:`RealData`).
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
    if accel_source not in ("recorded", "speed"):
        raise ValueError(f"accel_source must be 'recorded' or 'speed', got {accel_source!r}")
    rec = open_real_data(real_dir).carma(run)
    i = CARMA_VEHICLES.index(vehicle)
    time_s = rec.time_s
    what = f"carma:{run}:{vehicle}"
    speed_col = f"{vehicle}_avg_speed_driven_wheels"
    speed = _fill_gaps(rec.speed_mps[i], CARMA_DT_S, MAX_GAP_S, f"{what} {speed_col}")
    speed = _clip_speed(speed, time_s, what)
    recorded: np.ndarray | None = None
    if accel_source == "recorded":
        accel_col = f"{vehicle}_acceleration"
        recorded = _fill_gaps(rec.accel_mps2[i], CARMA_DT_S, MAX_GAP_S, f"{what} {accel_col}")
    return _build(time_s, speed, recorded, dt_s, source=what)


# --------------------------------------------------------------------------- NGSIM


def ngsim_lanes(real_dir: RealSource = None) -> list[int]:
    """Lane numbers with a platoon in the NGSIM file (or the packaged subset), sorted."""
    return open_real_data(real_dir).ngsim_lanes()


def load_ngsim(
    real_dir: RealSource,
    lane: int,
    row: int = NGSIM_LEAD_ROW,
    dt_s: float = 0.01,
    accel_source: AccelSource = "recorded",
) -> LeaderTrajectory:
    """Load one vehicle of an NGSIM I-80 platoon as a trajectory.

    Parameters
    ----------
    real_dir
        The real-data folder holding ``ngsim-i80/ngsim_i80_platoons.npz``, a
        :class:`RealData`, or None for the packaged subset.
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
    if accel_source not in ("recorded", "speed"):
        raise ValueError(f"accel_source must be 'recorded' or 'speed', got {accel_source!r}")
    platoon = open_real_data(real_dir).ngsim(lane)
    speed = platoon.speed_mps[row]
    accel = platoon.accel_mps2[row]
    what = f"ngsim:{lane}:{row}"
    if not (np.all(np.isfinite(speed)) and np.all(np.isfinite(accel))):
        raise ValueError(f"{what}: non-finite speed or acceleration samples")
    time_s = np.arange(speed.size) * NGSIM_DT_S
    speed = _clip_speed(speed, time_s, what)
    return _build(time_s, speed, accel if accel_source == "recorded" else None, dt_s, what)


# --------------------------------------------------------------------------- specs and sets


def _int_field(text: str, spec: str, field: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"trace spec {spec!r}: {field} {text!r} is not an integer") from None


def parse_lead_trace(
    spec: str, real_dir: RealSource = None, dt_s: float = 0.01
) -> LeaderTrajectory:
    """Load the preceding vehicle's trace named by ``spec``.

    Parameters
    ----------
    spec
        A CSV path (see :func:`load_csv_trace`), ``carma:RUN[:VEHICLE]`` (vehicle defaults to
        ``leader``) or ``ngsim:LANE[:ROW]`` (row defaults to 4, the platoon head).
    real_dir
        The real-data folder for the ``carma:`` and ``ngsim:`` forms; None reads them from the
        packaged subset, which holds every vehicle of every CARMA run and NGSIM platoon.
    dt_s
        Step (s) of the returned trajectory.
    """
    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    if kind in ("carma", "ngsim"):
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
    real_dir: RealSource = None,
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
    ``real_dir`` is a folder with the full sets, a :class:`RealData`, or None for the packaged
    subset; ``dt_s`` and ``accel_source`` are passed to :func:`load_carma` and
    :func:`load_ngsim`.

    Raises
    ------
    ValueError
        ``real_dir`` does not exist or holds neither CARMA runs nor the NGSIM file.
    """
    data = open_real_data(real_dir)
    if data.root is not None and not data.root.is_dir():
        raise ValueError(f"real data folder {data.root} does not exist")
    out: list[tuple[str, LeaderTrajectory]] = []
    carma_vehicles = CARMA_VEHICLES[:4] if include_preceding else CARMA_VEHICLES[:1]
    for run in data.carma_runs():
        for vehicle in carma_vehicles:
            traj = load_carma(data, run, vehicle, dt_s=dt_s, accel_source=accel_source)
            out.append((traj.source, traj))
    if data.has_ngsim():
        rows = range(NGSIM_LEAD_ROW, 0, -1) if include_preceding else [NGSIM_LEAD_ROW]
        for lane in data.ngsim_lanes():
            for row in rows:
                traj = load_ngsim(data, lane, row, dt_s=dt_s, accel_source=accel_source)
                out.append((traj.source, traj))
    if not out:
        raise ValueError(
            f"no real traces in {data.describe()}: expected carma/data*.csv or "
            f"ngsim-i80/{NGSIM_FILE}"
        )
    return out
