"""Data validation (paper section VI): the generator's preceding vehicle against real leaders.

The embedded generator (:mod:`raccon.world.leader`) drives the preceding vehicle in every
campaign, so its acceleration, jerk and spectrum set the difficulty of detection and the false
positive rate. This module compares them with recorded leaders (:mod:`raccon.world.traces`):
CARMA test-track runs (highway speeds) and NGSIM I-80 platoons (congested freeway), read from
a folder with the full sets or, by default, from the lossless subset of them packaged in
``raccon/data/real`` (same records, so the same statistics).

Everything is computed at one common rate, 10 Hz, because jerk and spectra depend on the
sampling rate: a 100 Hz generated trace is block-averaged to 10 Hz, a 10 Hz recording is kept
as it is. Jerk is the difference of the acceleration after the same 0.5 s centred moving
average for both. The real sets cover other regimes than the generator's 24 environments, so
besides all traces pooled, speed-matched subsets are compared (:data:`SPEED_REGIMES`).

The pure part is :func:`trajectory_stats` and :func:`compare`; :func:`write_validation_report`
and :func:`run_validation` are the I/O edge (Markdown, JSON, PNG).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal, stats

from raccon.world.environments import ENVIRONMENTS, Environment, get_environment
from raccon.world.leader import LeaderTrajectory, generate_leader
from raccon.world.traces import RealData, list_real_leaders, moving_average, open_real_data

VALIDATION_DT_S = 0.1
"""Common sampling step (s) of all statistics: 10 Hz, the rate of both real sets."""

SMOOTHING_S = 0.5
"""Centred moving average (s) applied to the acceleration before differencing it to jerk."""

PSD_SEGMENT_S = 51.2
"""Welch segment length (s); shorter stretches use their own length."""

PSD_MIN_SEGMENT_S = 12.8
"""Stretches shorter than this (s) do not enter the spectrum."""

LOW_FREQ_HZ = 0.1
"""Upper edge (Hz, inclusive) of the low band whose share of acceleration power is reported."""

LOWPASS_S = 2.0
"""Moving average (s) behind ``accel_std_lowpass_mps2``: the std of slow acceleration only,
robust to the measurement noise that dominates NGSIM above about 0.5 Hz."""

HARD_DECEL_MPS2 = 3.0
"""A hard-deceleration event is a run of 10 Hz samples with a < -3 m/s^2."""

STOP_SPEED_MPS = 0.5
ACCEL_THRESHOLDS_MPS2: tuple[float, ...] = (1.0, 2.0, 3.0)
SPEED_PERCENTILES: tuple[int, ...] = (5, 25, 50, 75, 95)
ACCEL_PERCENTILES: tuple[int, ...] = (1, 5, 50, 95, 99)

Traces = Sequence[tuple[str, LeaderTrajectory]]
Stats = dict[str, Any]


@dataclass(frozen=True)
class SpeedRegime:
    """A speed-matched subset: samples with ``v_min_mps <= v <= v_max_mps`` of some families.

    A family is what :func:`trace_family` returns for a trace's name (``generator:highway``,
    ``carma``, ``ngsim``); an empty tuple means every trace of that side.
    """

    name: str
    description: str
    synthetic_families: tuple[str, ...]
    real_families: tuple[str, ...]
    v_min_mps: float
    v_max_mps: float


SPEED_REGIMES: tuple[SpeedRegime, ...] = (
    SpeedRegime(
        "highway",
        "generator highway environments vs CARMA test-track runs, v >= 15 m/s",
        ("generator:highway",),
        ("carma",),
        15.0,
        math.inf,
    ),
    SpeedRegime(
        "congested",
        "generator city and suburban environments vs NGSIM I-80 congestion, 0.5-16 m/s",
        ("generator:city", "generator:suburban"),
        ("ngsim",),
        0.5,
        16.0,
    ),
    SpeedRegime(
        "moving",
        "all traces, moving samples only (v >= 0.5 m/s); the two sides mix regimes in "
        "different proportions",
        (),
        (),
        0.5,
        math.inf,
    ),
)


def trace_family(name: str) -> str:
    """Group of a trace by its name: ``generator:{terrain}`` or the prefix before ``:``.

    >>> trace_family("generator:city-day-clear"), trace_family("carma:5:leader")
    ('generator:city', 'carma')
    """
    head, _, rest = name.partition(":")
    if head == "generator" and rest:
        return f"generator:{rest.split('-')[0]}"
    return head


# --------------------------------------------------------------------------- preparation


@dataclass(frozen=True)
class _Prepared:
    """One trace at the common rate; ``jerk_mps3[k]`` lies between samples k and k + 1."""

    name: str
    dt_s: float
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    jerk_mps3: np.ndarray


def _resample(x: np.ndarray, dt_s: float, new_dt_s: float) -> np.ndarray:
    ratio = new_dt_s / dt_s
    r = int(round(ratio))
    if r >= 1 and abs(ratio - r) < 1e-6:
        if r == 1:
            return np.asarray(x, dtype=float)
        n = x.size // r
        return np.asarray(x[: n * r].reshape(n, r).mean(axis=1), dtype=float)
    t = np.arange(x.size) * dt_s
    grid = np.arange(int(math.floor(t[-1] / new_dt_s + 1e-9)) + 1) * new_dt_s
    return np.asarray(np.interp(grid, t, x), dtype=float)


def _prepare(
    name: str,
    traj: LeaderTrajectory,
    dt_s: float = VALIDATION_DT_S,
    smoothing_s: float = SMOOTHING_S,
) -> _Prepared:
    """Resample to ``dt_s`` (block means when the step divides, else interpolation), add jerk."""
    speed = _resample(np.asarray(traj.speed_mps, dtype=float), traj.dt_s, dt_s)
    accel = _resample(np.asarray(traj.accel_mps2, dtype=float), traj.dt_s, dt_s)
    smooth = moving_average(accel, int(round(smoothing_s / dt_s)))
    jerk = np.diff(smooth) / dt_s
    return _Prepared(name, dt_s, speed, accel, jerk)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Start and stop indices of the runs of True in ``mask``."""
    padded = np.concatenate(([0], mask.astype(np.int8), [0]))
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _psd(
    parts: list[tuple[np.ndarray, np.ndarray]], dt_s: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Length-weighted Welch PSD of acceleration over the masked stretches of each part.

    Returns the common frequency grid (Hz) and the density ((m/s^2)^2/Hz), or None when no
    stretch is at least :data:`PSD_MIN_SEGMENT_S` long.
    """
    nperseg = int(round(PSD_SEGMENT_S / dt_s))
    min_len = int(round(PSD_MIN_SEGMENT_S / dt_s))
    freq = np.fft.rfftfreq(nperseg, dt_s)
    total = np.zeros_like(freq)
    weight = 0
    for accel, mask in parts:
        for a, b in _runs(mask):
            length = b - a
            if length < min_len:
                continue
            f, p = signal.welch(
                accel[a:b], fs=1.0 / dt_s, nperseg=min(nperseg, length), detrend="constant"
            )
            total += length * np.interp(freq, f, p)
            weight += length
    if weight == 0:
        return freq, None
    return freq, total / weight


def _percentiles(x: np.ndarray, qs: Sequence[int], prefix: str, unit: str) -> Stats:
    values = np.percentile(x, qs)
    return {f"{prefix}_p{q}_{unit}": float(v) for q, v in zip(qs, values, strict=True)}


def _stats(
    parts: list[_Prepared], v_min_mps: float = -math.inf, v_max_mps: float = math.inf
) -> Stats:
    """Pooled statistics of the samples with ``v_min_mps <= v <= v_max_mps`` (empty: n = 0)."""
    dt_s = parts[0].dt_s if parts else VALIDATION_DT_S
    speed, accel, jerk = _masked(parts, v_min_mps, v_max_mps)
    psd_parts = [
        (p.accel_mps2, (p.speed_mps >= v_min_mps) & (p.speed_mps <= v_max_mps)) for p in parts
    ]
    lowpass_l, n_events = [], 0
    for accel_p, mask in psd_parts:
        lowpass_l.append(moving_average(accel_p, int(round(LOWPASS_S / dt_s)))[mask])
        n_events += len(_runs((accel_p < -HARD_DECEL_MPS2) & mask))
    out: Stats = {
        "n_traces": len(parts),
        "n_samples": int(speed.size),
        "duration_s": float(speed.size * dt_s),
    }
    if speed.size < 2 or jerk.size < 1:
        return out
    out.update(
        {
            "speed_mean_mps": float(speed.mean()),
            "speed_std_mps": float(speed.std()),
            **_percentiles(speed, SPEED_PERCENTILES, "speed", "mps"),
            "speed_max_mps": float(speed.max()),
            "accel_mean_mps2": float(accel.mean()),
            "accel_std_mps2": float(accel.std()),
            **_percentiles(accel, ACCEL_PERCENTILES, "accel", "mps2"),
            "accel_min_mps2": float(accel.min()),
            "accel_max_mps2": float(accel.max()),
            "accel_std_lowpass_mps2": float(np.concatenate(lowpass_l).std()),
            "hard_decel_per_h": float(n_events / (speed.size * dt_s / 3600.0)),
        }
    )
    for thr in ACCEL_THRESHOLDS_MPS2:
        out[f"frac_abs_accel_gt_{thr:g}"] = float(np.mean(np.abs(accel) > thr))
    out.update(
        {
            "jerk_std_mps3": float(jerk.std()),
            "jerk_p1_mps3": float(np.percentile(jerk, 1)),
            "jerk_p99_mps3": float(np.percentile(jerk, 99)),
            "abs_jerk_p99_mps3": float(np.percentile(np.abs(jerk), 99)),
            "stop_frac": float(np.mean(speed < STOP_SPEED_MPS)),
        }
    )
    corr = np.nan
    if speed.std() > 0 and accel.std() > 0:
        corr = float(np.corrcoef(speed, accel)[0, 1])
    out["speed_accel_corr"] = corr
    freq, psd = _psd(psd_parts, dt_s)
    if psd is not None and psd.sum() > 0:
        out["psd_centroid_hz"] = float(np.sum(freq * psd) / np.sum(psd))
        out["psd_low_share"] = float(np.sum(psd[freq <= LOW_FREQ_HZ + 1e-12]) / np.sum(psd))
        out["psd_freq_hz"] = [float(f) for f in freq]
        out["psd_accel_mps2_sq_per_hz"] = [float(v) for v in psd]
    return out


# --------------------------------------------------------------------------- pure API


def trajectory_stats(traj: LeaderTrajectory, resample_dt_s: float = VALIDATION_DT_S) -> Stats:
    """Driving statistics of one trajectory, computed at the common step ``resample_dt_s``.

    Returns
    -------
    dict
        ``speed_*_mps`` (mean, std, p5..p95, max), ``accel_*_mps2`` (mean, std, p1, p5, p50,
        p95, p99, min, max), ``frac_abs_accel_gt_{1,2,3}`` (share of time with |a| above that
        many m/s^2), ``jerk_std_mps3``, ``jerk_p1_mps3``, ``jerk_p99_mps3``,
        ``abs_jerk_p99_mps3`` (jerk of the 0.5 s moving-averaged acceleration),
        ``accel_std_lowpass_mps2`` (std after a 2 s moving average), ``hard_decel_per_h``
        (runs of a < -3 m/s^2 per hour of the selected samples),
        ``stop_frac`` (share of time below 0.5 m/s), ``speed_accel_corr``, and the Welch
        spectrum of the acceleration: ``psd_freq_hz``, ``psd_accel_mps2_sq_per_hz``
        ((m/s^2)^2/Hz), ``psd_centroid_hz`` and ``psd_low_share`` (power at f <= 0.1 Hz over
        all power). Also ``n_samples``, ``duration_s`` and ``source``.
    """
    if not (math.isfinite(resample_dt_s) and resample_dt_s > 0):
        raise ValueError(f"resample_dt_s must be positive, got {resample_dt_s!r}")
    out = _stats([_prepare(traj.source, traj, resample_dt_s)])
    out["source"] = traj.source
    return out


def _select(parts: list[_Prepared], families: tuple[str, ...]) -> list[_Prepared]:
    if not families:
        return parts
    return [p for p in parts if trace_family(p.name) in families]


def _masked(parts: list[_Prepared], v_min: float, v_max: float) -> tuple[np.ndarray, ...]:
    speed, accel, jerk = [], [], []
    for p in parts:
        mask = (p.speed_mps >= v_min) & (p.speed_mps <= v_max)
        speed.append(p.speed_mps[mask])
        accel.append(p.accel_mps2[mask])
        jerk.append(p.jerk_mps3[mask[:-1] & mask[1:]])
    if not parts:
        return np.empty(0), np.empty(0), np.empty(0)
    return np.concatenate(speed), np.concatenate(accel), np.concatenate(jerk)


def _ks(a: np.ndarray, b: np.ndarray) -> float | None:
    if a.size == 0 or b.size == 0:
        return None
    return float(stats.ks_2samp(a, b).statistic)


def _ks_block(syn: list[_Prepared], real: list[_Prepared], v_min: float, v_max: float) -> Stats:
    s_speed, s_accel, s_jerk = _masked(syn, v_min, v_max)
    r_speed, r_accel, r_jerk = _masked(real, v_min, v_max)
    return {
        "speed": _ks(s_speed, r_speed),
        "accel": _ks(s_accel, r_accel),
        "jerk": _ks(s_jerk, r_jerk),
        "n_synthetic": int(s_accel.size),
        "n_real": int(r_accel.size),
    }


def compare(
    synthetic: Traces,
    real: Traces,
    regimes: Sequence[SpeedRegime] = SPEED_REGIMES,
    resample_dt_s: float = VALIDATION_DT_S,
) -> Stats:
    """Compare generated and real preceding-vehicle driving.

    Parameters
    ----------
    synthetic, real
        ``(name, trajectory)`` pairs; names give the family (:func:`trace_family`).
    regimes
        Speed-matched subsets compared in addition to the pooled groups.
    resample_dt_s
        Common step (s) of all statistics.

    Returns
    -------
    dict
        ``per_trace`` ({"synthetic"|"real": {name: stats}}), ``groups`` (pooled stats of
        ``synthetic``, ``real`` and each family), ``ks`` (two-sample Kolmogorov-Smirnov
        distance D of the pooled speed, acceleration and jerk samples, synthetic vs real) and
        ``regimes`` ({name: {description, v_min_mps, v_max_mps, synthetic, real, ks}}). Samples
        are autocorrelated, so D is reported without a p-value.
    """
    if not synthetic or not real:
        raise ValueError("compare needs at least one synthetic and one real trace")
    syn = [_prepare(name, traj, resample_dt_s) for name, traj in synthetic]
    rea = [_prepare(name, traj, resample_dt_s) for name, traj in real]
    groups: dict[str, Stats] = {"synthetic": _stats(syn), "real": _stats(rea)}
    for side in (syn, rea):
        for family in dict.fromkeys(trace_family(p.name) for p in side):
            groups[family] = _stats(_select(side, (family,)))
    regime_out: dict[str, Stats] = {}
    for regime in regimes:
        s_sel = _select(syn, regime.synthetic_families)
        r_sel = _select(rea, regime.real_families)
        regime_out[regime.name] = {
            "description": regime.description,
            "synthetic_families": list(regime.synthetic_families) or ["all"],
            "real_families": list(regime.real_families) or ["all"],
            "v_min_mps": regime.v_min_mps,
            "v_max_mps": regime.v_max_mps,
            "synthetic": _stats(s_sel, regime.v_min_mps, regime.v_max_mps),
            "real": _stats(r_sel, regime.v_min_mps, regime.v_max_mps),
            "ks": _ks_block(s_sel, r_sel, regime.v_min_mps, regime.v_max_mps),
        }
    return {
        "settings": {
            "resample_dt_s": resample_dt_s,
            "smoothing_s": SMOOTHING_S,
            "psd_segment_s": PSD_SEGMENT_S,
            "low_freq_hz": LOW_FREQ_HZ,
            "stop_speed_mps": STOP_SPEED_MPS,
        },
        "per_trace": {
            "synthetic": {p.name: _stats([p]) for p in syn},
            "real": {p.name: _stats([p]) for p in rea},
        },
        "groups": groups,
        "ks": _ks_block(syn, rea, -math.inf, math.inf),
        "regimes": regime_out,
    }


# --------------------------------------------------------------------------- findings

_FINDING_KEYS: tuple[tuple[str, str, str], ...] = (
    ("accel_std_mps2", "acceleration std", "m/s^2"),
    ("accel_std_lowpass_mps2", "acceleration std after a 2 s moving average", "m/s^2"),
    ("hard_decel_per_h", "rate of hard decelerations (a < -3 m/s^2)", "per h"),
    ("frac_abs_accel_gt_1", "share of time with |a| > 1 m/s^2", ""),
    ("abs_jerk_p99_mps3", "99th percentile of |jerk|", "m/s^3"),
    ("jerk_std_mps3", "jerk std", "m/s^3"),
    ("psd_centroid_hz", "acceleration spectral centroid", "Hz"),
    ("psd_low_share", "share of acceleration power at <= 0.1 Hz", ""),
)


def findings(result: Stats, factor: float = 1.5, ks_limit: float = 0.2) -> list[str]:
    """Sentences naming the statistics where the generator differs from the real data.

    A statistic is named when synthetic and real differ by more than ``factor`` times in a
    regime; a KS distance above ``ks_limit`` is named too.
    """
    out: list[str] = []
    for name, reg in result["regimes"].items():
        s, r = reg["synthetic"], reg["real"]
        if "accel_std_mps2" not in s or "accel_std_mps2" not in r:
            out.append(f"Regime {name}: too few samples on one side to compare.")
            continue
        for key, label, unit in _FINDING_KEYS:
            a, b = s.get(key), r.get(key)
            if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)):
                continue
            u = f" {unit}" if unit else ""
            if b == 0:
                if a > 0:
                    out.append(
                        f"Regime {name}: the generator's {label} is {a:.3g}{u}; the real "
                        "data have none."
                    )
                continue
            ratio = a / b
            if ratio > factor or ratio < 1.0 / factor:
                out.append(
                    f"Regime {name}: the generator's {label} is {a:.3g}{u} against "
                    f"{b:.3g}{u} in the real data ({ratio:.2f}x)."
                )
        for key in ("accel", "jerk"):
            d = reg["ks"].get(key)
            if d is not None and d > ks_limit:
                out.append(
                    f"Regime {name}: the {key} distributions differ (KS distance D = {d:.2f})."
                )
        alt = result.get("sensitivity", {}).get(name)
        if alt is not None:
            for key in ("accel", "jerk"):
                d, d_alt = reg["ks"].get(key), alt["ks"].get(key)
                if d is not None and d_alt is not None and abs(d - d_alt) > 0.1:
                    out.append(
                        f"Regime {name}: with the real acceleration derived from speed the "
                        f"{key} KS distance is {d_alt:.2f} instead of {d:.2f}, so that gap "
                        "comes mostly from how the real acceleration was measured."
                    )
    return out


# --------------------------------------------------------------------------- report (I/O)


def _fmt(x: Any) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool | str):
        return str(x)
    if isinstance(x, int):
        return str(x)
    if isinstance(x, float):
        if not math.isfinite(x):
            return "-" if math.isnan(x) else ("inf" if x > 0 else "-inf")
        if abs(x) < 1e-9:
            return "0"
        return f"{x:.3g}" if abs(x) >= 1e-3 else f"{x:.2e}"
    return str(x)


_TABLE_KEYS: tuple[str, ...] = (
    "n_traces",
    "duration_s",
    "speed_mean_mps",
    "speed_std_mps",
    "speed_p5_mps",
    "speed_p50_mps",
    "speed_p95_mps",
    "stop_frac",
    "accel_mean_mps2",
    "accel_std_mps2",
    "accel_p1_mps2",
    "accel_p5_mps2",
    "accel_p50_mps2",
    "accel_p95_mps2",
    "accel_p99_mps2",
    "accel_std_lowpass_mps2",
    "hard_decel_per_h",
    "frac_abs_accel_gt_1",
    "frac_abs_accel_gt_2",
    "frac_abs_accel_gt_3",
    "jerk_std_mps3",
    "jerk_p1_mps3",
    "jerk_p99_mps3",
    "abs_jerk_p99_mps3",
    "speed_accel_corr",
    "psd_centroid_hz",
    "psd_low_share",
)


_SENSITIVITY_KEYS: tuple[str, ...] = (
    "accel_std_mps2",
    "accel_std_lowpass_mps2",
    "frac_abs_accel_gt_1",
    "frac_abs_accel_gt_2",
    "jerk_std_mps3",
    "abs_jerk_p99_mps3",
    "psd_centroid_hz",
    "psd_low_share",
    "ks_accel",
    "ks_jerk",
)


def _table(columns: dict[str, Stats], keys: Sequence[str] = _TABLE_KEYS) -> list[str]:
    names = list(columns)
    lines = ["| statistic | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for key in keys:
        lines.append(
            f"| {key} | " + " | ".join(_fmt(columns[n].get(key)) for n in names) + " |"
        )
    return lines


def _markdown(result: Stats, figures: list[str]) -> str:
    g = result["groups"]
    s = result["settings"]
    lines = [
        "# Data validation: generated vs real preceding-vehicle driving",
        "",
        *(
            [f"Real leaders read from {result['real_source']}.", ""]
            if result.get("real_source")
            else []
        ),
        "Statistics at a common rate of "
        f"{1 / s['resample_dt_s']:.0f} Hz; jerk is the difference of the acceleration after a "
        f"{s['smoothing_s']} s centred moving average; spectra are Welch estimates with "
        f"{s['psd_segment_s']} s segments (shorter stretches use their own length); "
        f"`psd_low_share` is the share of acceleration power at f <= {s['low_freq_hz']} Hz; "
        f"`stop_frac` is the share of time below {s['stop_speed_mps']} m/s. "
        "KS is the two-sample Kolmogorov-Smirnov distance D (0 = same distribution, 1 = "
        "disjoint); samples are autocorrelated, so no p-value is given.",
        "",
        "## Speed-matched regimes",
        "",
    ]
    for name, reg in result["regimes"].items():
        ks = reg["ks"]
        lines += [
            f"### {name}: {reg['description']}",
            "",
            f"Synthetic families: {', '.join(reg['synthetic_families'])}; real families: "
            f"{', '.join(reg['real_families'])}. KS distance: speed {_fmt(ks['speed'])}, "
            f"acceleration {_fmt(ks['accel'])}, jerk {_fmt(ks['jerk'])} "
            f"({ks['n_synthetic']} vs {ks['n_real']} samples).",
            "",
            *_table({"synthetic": reg["synthetic"], "real": reg["real"]}),
            "",
        ]
    if "sensitivity" in result:
        lines += [
            "## Sensitivity: real acceleration derived from speed",
            "",
            "The same regimes with the real acceleration taken as the derivative of the "
            "recorded speed (central differences, 0.5 s moving average) instead of the "
            "recorded acceleration signal. Where a KS distance drops, the gap came from the "
            "measurement of the real acceleration rather than from the driving.",
            "",
        ]
        for name, alt in result["sensitivity"].items():
            reg = result["regimes"][name]
            cols = {
                "synthetic": dict(reg["synthetic"]),
                "real (recorded a)": dict(reg["real"]),
                "real (a from speed)": dict(alt["real"]),
            }
            for col, ks_src in zip(cols.values(), (None, reg["ks"], alt["ks"]), strict=True):
                for key in ("accel", "jerk"):
                    col[f"ks_{key}"] = None if ks_src is None else ks_src[key]
            lines += [f"### {name}", "", *_table(cols, _SENSITIVITY_KEYS), ""]
    ks = result["ks"]
    lines += [
        "## All traces pooled, by family",
        "",
        f"KS distance, all synthetic vs all real samples: speed {_fmt(ks['speed'])}, "
        f"acceleration {_fmt(ks['accel'])}, jerk {_fmt(ks['jerk'])}.",
        "",
        *_table(g),
        "",
        "## Per trace",
        "",
        "| trace | duration_s | speed_mean_mps | stop_frac | accel_std_mps2 | "
        "abs_jerk_p99_mps3 | psd_centroid_hz |",
        "|---|---|---|---|---|---|---|",
    ]
    for side in ("synthetic", "real"):
        for name, st in result["per_trace"][side].items():
            lines.append(
                f"| {name} | "
                + " | ".join(
                    _fmt(st.get(k))
                    for k in (
                        "duration_s",
                        "speed_mean_mps",
                        "stop_frac",
                        "accel_std_mps2",
                        "abs_jerk_p99_mps3",
                        "psd_centroid_hz",
                    )
                )
                + " |"
            )
    found = findings(result)
    lines += [
        "",
        "## Where the generator looks unlike real driving",
        "",
        *(f"- {f}" for f in found),
        *(["- No statistic differs by more than 1.5x in any regime."] if not found else []),
        "",
        "Caveats: both real sets are small (minutes, not hours). CARMA is a closed test track "
        "with scripted speed profiles and long standstills at the ends of each run; its "
        "recorded acceleration is the vehicle-bus signal quantised to about 0.1 m/s^2, so "
        "most cruise samples are exactly 0, which alone makes the KS distances of acceleration "
        "and jerk large (see the sensitivity section). NGSIM acceleration comes from video "
        "tracking, is noisy and clipped at +-3.41 m/s^2; above about 0.5 Hz its spectrum, its "
        "jerk and its count of hard decelerations are mostly tracking noise, so in the "
        "congested regime `accel_std_lowpass_mps2` and the spectrum below 0.3 Hz are the "
        "meaningful comparisons. NGSIM is freeway congestion, the generator's city and "
        "suburban environments are signalised roads: the congested regime matches speeds, "
        "not situations. Treat the numbers as a realism check, not as a benchmark.",
        "",
        "## Figures",
        "",
        *(f"![{f}]({f})" for f in figures),
        "",
    ]
    return "\n".join(lines)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")


def _without_psd_arrays(st: Stats) -> Stats:
    return {k: v for k, v in st.items() if k not in ("psd_freq_hz", "psd_accel_mps2_sq_per_hz")}


def _clean(x: Any) -> Any:
    """Replace non-finite floats by None so the JSON stays standard."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    if isinstance(x, float):
        return float(f"{x:.6g}") if math.isfinite(x) else None
    return x


def write_validation_report(
    out_dir: str | Path,
    synthetic: Traces,
    real: Traces,
    sensitivity: Traces | None = None,
    real_source: str | None = None,
) -> Path:
    """Compare, then write ``validation.md``, ``validation.json`` and PNG figures.

    Parameters
    ----------
    out_dir
        Output folder (created).
    synthetic, real
        ``(name, trajectory)`` pairs, see :func:`compare`.
    sensitivity
        Optionally the same real traces with the acceleration derived from speed; the regimes
        are then compared a second time (``sensitivity`` in the JSON, one more section in the
        Markdown), which shows how much of a gap is due to the recorded acceleration signal
        (CARMA's 0.1 m/s^2 quantisation, NGSIM's noise).
    real_source
        Where the real traces come from (a folder, the packaged subset); named in the report
        and stored as ``real_source`` in the JSON.

    Returns
    -------
    Path
        The Markdown report, ``out_dir/validation.md``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result = compare(synthetic, real)
    if real_source is not None:
        result["real_source"] = real_source
    if sensitivity:
        result["sensitivity"] = compare(synthetic, sensitivity)["regimes"]
    figures = _plot_all(out, synthetic, real, result)
    slim = dict(result)
    slim["per_trace"] = {  # per-trace spectra stay out of the JSON; group spectra are kept
        side: {name: _without_psd_arrays(st) for name, st in traces.items()}
        for side, traces in result["per_trace"].items()
    }
    (out / "validation.json").write_text(
        json.dumps(_clean(slim), indent=1, default=_json_default) + "\n"
    )
    md = out / "validation.md"
    md.write_text(_markdown(result, figures))
    return md


def run_validation(
    real_dir: str | Path | RealData | None,
    out_dir: str | Path,
    envs: Sequence[Environment | str] | None = None,
    minutes: float = 15.0,
    seed: int = 0,
) -> Path:
    """Generate leaders for ``envs``, load the real leaders, write the validation report.

    Parameters
    ----------
    real_dir
        Folder with the full ``carma/`` and ``ngsim-i80/`` sets
        (:func:`raccon.world.traces.list_real_leaders`), or None for the subset packaged in
        ``raccon/data/real``: the same records, so the same statistics. The report names the
        source (``real_source`` in the JSON).
    out_dir
        Where the report goes.
    envs
        Environments (or their names); default all 24.
    minutes
        Generated driving per environment (min), at the simulation's 0.01 s step.
    seed
        Environment ``i`` uses ``default_rng(SeedSequence([seed, i, 1]))``.

    Returns
    -------
    Path
        ``out_dir/validation.md``.
    """
    if real_dir is not None and not isinstance(real_dir, RealData):
        real_path = Path(real_dir)
        if not real_path.is_dir() or not any(real_path.iterdir()):
            raise ValueError(f"real data folder {real_path} does not exist or is empty")
    data = open_real_data(real_dir)
    if not (math.isfinite(minutes) and minutes > 0):
        raise ValueError(f"minutes must be positive, got {minutes!r}")
    chosen = list(ENVIRONMENTS.values()) if envs is None else [
        get_environment(e) if isinstance(e, str) else e for e in envs
    ]
    if not chosen:
        raise ValueError("no environment given")
    synthetic = []
    for env in chosen:
        rng = np.random.default_rng(np.random.SeedSequence([seed, env.index, 1]))
        traj = generate_leader(env, minutes * 60.0, rng, dt_s=0.01)
        synthetic.append((traj.source, traj))
    real = list_real_leaders(data, dt_s=VALIDATION_DT_S)
    from_speed = list_real_leaders(data, dt_s=VALIDATION_DT_S, accel_source="speed")
    return write_validation_report(
        out_dir, synthetic, real, sensitivity=from_speed, real_source=data.describe()
    )


# --------------------------------------------------------------------------- figures

_SYN_COLOR = "tab:blue"
_REAL_COLOR = "tab:orange"
_FAMILY_COLORS = {
    "generator:highway": "tab:blue",
    "generator:suburban": "tab:cyan",
    "generator:city": "tab:purple",
    "carma": "tab:orange",
    "ngsim": "tab:red",
}


def _family_color(family: str, i: int) -> str:
    return _FAMILY_COLORS.get(family, f"C{(i + 5) % 10}")


def _window(p: _Prepared, length: int, target_speed: float) -> slice:
    """The window of ``length`` samples whose mean speed is closest to ``target_speed``."""
    if p.speed_mps.size <= length:
        return slice(0, p.speed_mps.size)
    c = np.concatenate(([0.0], np.cumsum(p.speed_mps)))
    starts = np.arange(0, p.speed_mps.size - length + 1, max(1, length // 20))
    means = (c[starts + length] - c[starts]) / length
    k = int(starts[np.argmin(np.abs(means - target_speed))])
    return slice(k, k + length)


TRACE_PLOT_S = 300.0
"""Longest stretch (s) shown per trace in the acceleration-trace figure."""


def _most_moving_window(parts: list[_Prepared], max_s: float) -> tuple[_Prepared, slice]:
    """The trace and window of at most ``max_s`` seconds with the largest moving share."""
    best: tuple[float, _Prepared, slice] | None = None
    for p in parts:
        length = min(p.speed_mps.size, int(round(max_s / p.dt_s)))
        moving = np.concatenate(([0], np.cumsum(p.speed_mps >= STOP_SPEED_MPS)))
        for start in range(0, p.speed_mps.size - length + 1, max(1, int(round(10.0 / p.dt_s)))):
            share = float(moving[start + length] - moving[start]) / length
            if best is None or share > best[0] + 1e-9:
                best = (share, p, slice(start, start + length))
    assert best is not None
    return best[1], best[2]


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _plot_all(out: Path, synthetic: Traces, real: Traces, result: Stats) -> list[str]:
    """Write the figures; they use ``matplotlib.figure.Figure`` directly (no pyplot state)."""
    syn = [_prepare(n, t) for n, t in synthetic]
    rea = [_prepare(n, t) for n, t in real]
    names = [
        "validation_accel_traces.png",
        "validation_distributions.png",
        "validation_psd.png",
        "validation_speed_accel.png",
    ]
    _plot_traces(out / names[0], syn, rea)
    _plot_distributions(out / names[1], syn, rea, result)
    _plot_psd(out / names[2], result)
    _plot_speed_accel(out / names[3], syn, rea)
    return names


def _plot_traces(path: Path, syn: list[_Prepared], rea: list[_Prepared]) -> None:
    """Real acceleration traces next to generated ones of the same length and mean speed."""
    from matplotlib.figure import Figure

    pairs: list[tuple[_Prepared, slice, _Prepared, slice]] = []
    for family in dict.fromkeys(trace_family(p.name) for p in rea):
        real_p, r_sl = _most_moving_window(_select(rea, (family,)), TRACE_PLOT_S)
        length = r_sl.stop - r_sl.start
        target = float(real_p.speed_mps[r_sl].mean())
        fams = next(
            (reg.synthetic_families for reg in SPEED_REGIMES if family in reg.real_families), ()
        )
        cands = _select(syn, fams) or syn
        best = min(
            cands,
            key=lambda p: abs(float(p.speed_mps[_window(p, length, target)].mean()) - target),
        )
        pairs.append((real_p, r_sl, best, _window(best, length, target)))
    fig = Figure(figsize=(14, 3.6 * max(1, len(pairs))))
    axes = fig.subplots(max(1, len(pairs)), 2, squeeze=False)
    for row, (rp, rs, sp, ss) in enumerate(pairs):
        for col, (p, sl, color) in enumerate(((rp, rs, _REAL_COLOR), (sp, ss, _SYN_COLOR))):
            ax = axes[row, col]
            t = np.arange(sl.stop - sl.start) * p.dt_s
            ax.plot(t, p.accel_mps2[sl], color=color, lw=0.8, label="acceleration")
            ax.set_xlabel("time (s)")
            ax.set_ylabel("acceleration (m/s$^2$)")
            ax.set_ylim(-4, 4)
            ax.grid(alpha=0.3)
            ax2 = ax.twinx()
            ax2.plot(t, p.speed_mps[sl], color="0.4", lw=0.8, ls="--", label="speed")
            ax2.set_ylabel("speed (m/s)")
            ax2.set_ylim(0, 32)
            kind = "real" if col == 0 else "synthetic"
            ax.set_title(
                f"{kind}: {p.name}, {sl.start * p.dt_s:.0f}-{sl.stop * p.dt_s:.0f} s", fontsize=10
            )
            h1, l1 = ax.get_legend_handles_labels()
            h2, l2 = ax2.get_legend_handles_labels()
            ax.legend(h1 + h2, l1 + l2, loc="upper right", fontsize=8)
    fig.suptitle("Acceleration traces of similar length and mean speed (10 Hz)")
    _save(fig, path)


def _plot_distributions(
    path: Path, syn: list[_Prepared], rea: list[_Prepared], result: Stats
) -> None:
    from matplotlib.figure import Figure

    regimes = [r for r in SPEED_REGIMES if r.name in result["regimes"]]
    fig = Figure(figsize=(15, 3.8 * len(regimes)))
    axes = fig.subplots(len(regimes), 3, squeeze=False)
    a_bins = np.linspace(-6, 4, 101)
    j_bins = np.linspace(-10, 10, 101)
    for row, reg in enumerate(regimes):
        ks = result["regimes"][reg.name]["ks"]
        s_data = _masked(_select(syn, reg.synthetic_families), reg.v_min_mps, reg.v_max_mps)
        r_data = _masked(_select(rea, reg.real_families), reg.v_min_mps, reg.v_max_mps)
        sides = ((s_data, _SYN_COLOR, "synthetic"), (r_data, _REAL_COLOR, "real"))
        for data, color, label in sides:
            _, accel, jerk = data
            if accel.size == 0:
                continue
            axes[row, 0].hist(accel, bins=a_bins, density=True, histtype="step", color=color,
                              label=label, lw=1.3)
            xs = np.sort(accel)
            axes[row, 1].plot(xs, np.arange(1, xs.size + 1) / xs.size, color=color, label=label)
            if jerk.size:
                axes[row, 2].hist(jerk, bins=j_bins, density=True, histtype="step",
                                  color=color, label=label, lw=1.3)
        axes[row, 0].set_yscale("log")
        axes[row, 2].set_yscale("log")
        axes[row, 0].set_title(f"{reg.name}: acceleration (KS D = {_fmt(ks['accel'])})",
                               fontsize=10)
        axes[row, 1].set_title(f"{reg.name}: acceleration CDF", fontsize=10)
        axes[row, 2].set_title(f"{reg.name}: jerk (KS D = {_fmt(ks['jerk'])})", fontsize=10)
        axes[row, 0].set_xlabel("acceleration (m/s$^2$)")
        axes[row, 1].set_xlabel("acceleration (m/s$^2$)")
        axes[row, 2].set_xlabel("jerk (m/s$^3$)")
        axes[row, 0].set_ylabel("density (log)")
        axes[row, 1].set_ylabel("cumulative share")
        axes[row, 1].set_xlim(-4, 4)
        axes[row, 2].set_ylabel("density (log)")
        for ax in axes[row]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.suptitle("Distributions in speed-matched regimes (10 Hz, jerk after 0.5 s smoothing)")
    _save(fig, path)


def _plot_psd(path: Path, result: Stats) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(14, 5))
    ax_f, ax_r = fig.subplots(1, 2)
    for i, (family, st) in enumerate(result["groups"].items()):
        if family in ("synthetic", "real") or "psd_freq_hz" not in st:
            continue
        f = np.asarray(st["psd_freq_hz"])[1:]
        p = np.asarray(st["psd_accel_mps2_sq_per_hz"])[1:]
        real_family = not family.startswith("generator")
        ax_f.loglog(f, p, color=_family_color(family, i), ls="--" if real_family else "-",
                    label=f"{family} (centroid {st['psd_centroid_hz']:.2f} Hz)")
    for i, (name, reg) in enumerate(result["regimes"].items()):
        for side, ls in (("synthetic", "-"), ("real", "--")):
            st = reg[side]
            if "psd_freq_hz" not in st:
                continue
            f = np.asarray(st["psd_freq_hz"])[1:]
            p = np.asarray(st["psd_accel_mps2_sq_per_hz"])[1:]
            ax_r.loglog(f, p, color=f"C{i}", ls=ls, label=f"{name} {side}")
    ax_f.set_title("Acceleration PSD by family (whole traces)")
    ax_r.set_title("Acceleration PSD by regime (solid synthetic, dashed real)")
    for ax in (ax_f, ax_r):
        ax.axvline(LOW_FREQ_HZ, color="0.6", lw=0.8, ls=":")
        ax.set_xlabel("frequency (Hz)")
        ax.set_ylabel("PSD ((m/s$^2$)$^2$/Hz)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    _save(fig, path)


def _plot_speed_accel(path: Path, syn: list[_Prepared], rea: list[_Prepared]) -> None:
    from matplotlib.figure import Figure

    rng = np.random.default_rng(0)
    fig = Figure(figsize=(16, 5))
    axes = fig.subplots(1, 3)
    bins = np.arange(0.0, 32.0, 2.0)
    for ax, parts, title in ((axes[0], syn, "synthetic"), (axes[1], rea, "real")):
        families = list(dict.fromkeys(trace_family(p.name) for p in parts))
        for i, family in enumerate(families):
            speed, accel, _ = _masked(_select(parts, (family,)), -math.inf, math.inf)
            k = rng.choice(speed.size, size=min(speed.size, 4000), replace=False)
            ax.scatter(speed[k], accel[k], s=3, alpha=0.3, color=_family_color(family, i),
                       label=family)
        ax.set_title(f"{title}: speed vs acceleration (10 Hz samples, subsampled)")
        ax.set_xlabel("speed (m/s)")
        ax.set_ylabel("acceleration (m/s$^2$)")
        ax.set_xlim(0, 32)
        ax.set_ylim(-6, 4)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, markerscale=4)
    families = list(dict.fromkeys(trace_family(p.name) for p in [*syn, *rea]))
    for i, family in enumerate(families):
        speed, accel, _ = _masked(_select([*syn, *rea], (family,)), STOP_SPEED_MPS, math.inf)
        idx = np.digitize(speed, bins)
        centers, stds = [], []
        for b in range(1, bins.size):
            sel = idx == b
            if sel.sum() >= 50:
                centers.append(0.5 * (bins[b - 1] + bins[b]))
                stds.append(float(accel[sel].std()))
        real_family = not family.startswith("generator")
        axes[2].plot(centers, stds, marker="o", ms=3, color=_family_color(family, i),
                     ls="--" if real_family else "-", label=family)
    axes[2].set_title("acceleration std per 2 m/s speed bin (moving; dashed real)")
    axes[2].set_xlabel("speed (m/s)")
    axes[2].set_ylabel("acceleration std (m/s$^2$)")
    axes[2].grid(alpha=0.3)
    axes[2].legend(fontsize=8)
    _save(fig, path)
