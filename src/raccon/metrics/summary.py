"""Run summaries from the engine's online counters: THW bands, collision, TTC, comfort, severity.

THW is gap / ego speed, from the true state; samples with the ego below 1 m/s are left out
(``thw.excluded_low_speed`` says how many). The bands are the paper's: below 0.55 s (unsafe),
0.55-0.75 s (ideal) and above 0.75 s (inefficient).

Severity follows ComFASE's classes (Malik et al. 2022) and judges danger, not only the braking
it took to escape it (a forged ramp that holds the ego below 0.55 s for most of a drive, at a
minimum of 0.27 s, brakes gently and was ``negligible`` by deceleration alone):

* ``severe``: a collision; a peak deceleration of :data:`SEVERE_DECEL_MPS2` (5 m/s^2) or
  more; a minimum time headway below :data:`SEVERE_THW_S` (0.3 s, about half the CACC gap:
  the follower could not stop behind an emergency stop); a minimum time to collision below
  :data:`SEVERE_TTC_S` (1.5 s, the usual critical TTC); or :data:`SEVERE_BELOW_PTS` (10)
  points more time below 0.55 s than the benign run;
* ``benign`` (ComFASE's name for a moderate effect): a peak deceleration from
  :data:`BENIGN_DECEL_MPS2` (4.2 m/s^2); a minimum headway below :data:`BENIGN_THW_S`
  (0.45 s); a minimum TTC below :data:`BENIGN_TTC_S` (3 s) when the benign run's is not; or
  more than 1 point more time below 0.55 s than the benign run;
* ``negligible``: a measurable deviation from the benign run short of those;
* ``non-effective``: indistinguishable from the benign run of the same environment and seed.

A benign run is its own reference; the headway and TTC criteria then still apply (an
environment's own events can be dangerous), the time-below criteria do not.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from raccon.world import layout as lay

SEVERE_DECEL_MPS2 = 5.0
BENIGN_DECEL_MPS2 = 4.2
SEVERE_THW_S = 0.3
BENIGN_THW_S = 0.45
SEVERE_TTC_S = 1.5
BENIGN_TTC_S = 3.0
SEVERE_BELOW_PTS = 10.0
BENIGN_BELOW_PTS = 1.0


def _pct(x: float, n: float) -> float:
    return 100.0 * x / n if n > 0 else float("nan")


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def thw_summary(k: np.ndarray, attack: bool) -> dict[str, Any]:
    if attack:
        n, below, band, above = (k[lay.K_AN_THW], k[lay.K_A_BELOW], k[lay.K_A_BAND],
                                 k[lay.K_A_ABOVE])
        mn, mx, sm, low = k[lay.K_A_THW_MIN], k[lay.K_A_THW_MAX], k[lay.K_A_THW_SUM], k[
            lay.K_A_LOW]
    else:
        n, below, band, above = k[lay.K_N_THW], k[lay.K_BELOW], k[lay.K_BAND], k[lay.K_ABOVE]
        mn, mx, sm, low = k[lay.K_THW_MIN], k[lay.K_THW_MAX], k[lay.K_THW_SUM], k[lay.K_N_LOW]
    return {
        "below_pct": _pct(below, n) if n else None,
        "band_pct": _pct(band, n) if n else None,
        "above_pct": _pct(above, n) if n else None,
        "min_s": _finite_or_none(mn),
        "max_s": _finite_or_none(mx),
        "mean_s": float(sm / n) if n else None,
        "samples": int(n),
        "excluded_low_speed": int(low),
    }


def summarize(k: np.ndarray, s: np.ndarray, dt_s: float, n_vehicles: int,
              ego: int) -> dict[str, Any]:
    """Summary of one scenario from its metric row ``k`` and string rows ``s``."""
    steps = k[lay.K_STEPS]
    collided = bool(k[lay.K_COLLIDED])
    out: dict[str, Any] = {
        "thw": thw_summary(k, attack=False),
        "thw_attack": thw_summary(k, attack=True) if k[lay.K_ATTACK_STEPS] > 0 else None,
        "collision": collided,
        "collision_time_s": float(k[lay.K_COLLISION_T]) if collided else None,
        "collision_vehicle": int(k[lay.K_COLLIDED_VEH]) if collided else None,
        "min_ttc_s": _finite_or_none(k[lay.K_MIN_TTC]),
        "min_gap_m": _finite_or_none(k[lay.K_MIN_GAP]),
        "accel_rms_mps2": float(math.sqrt(k[lay.K_ACC_SQ] / steps)) if steps else None,
        "jerk_rms_mps3": float(math.sqrt(k[lay.K_JERK_SQ] / steps)) if steps else None,
        "peak_decel_mps2": float(max(0.0, k[lay.K_PEAK_DECEL])),
        "simulated_s": float(steps * dt_s),
        "attack_window_s": float(k[lay.K_ATTACK_STEPS] * dt_s),
        "no_comm_pct": _pct(k[lay.K_NO_COMM], steps),
        "held_tampered_pct": _pct(k[lay.K_HELD_TAMPERED], steps),
        "collision_avoidance_pct": _pct(k[lay.K_CA_MODE], k[lay.K_N_THW]),
        "messages": {
            "accepted": int(k[lay.K_ACCEPTED]),
            "rejected": int(k[lay.K_REJECTED]),
            "dropped": int(k[lay.K_DROPPED]),
            "flood_packets": int(round(k[lay.K_FLOOD_PKTS])),
        },
    }
    if n_vehicles > 2:
        out["string"] = string_summary(s, steps, n_vehicles)
        out["string_gain"] = out["string"]["speed_error_gain"]
    else:
        out["string_gain"] = None
    return out


def string_summary(s: np.ndarray, steps: float, n_vehicles: int) -> dict[str, Any]:
    """How speed and spacing errors grow along the string (follower 1 to the last)."""
    speed = [math.sqrt(s[j, lay.S_SPEED_ERR_SQ] / steps) for j in range(1, n_vehicles)]
    spacing = [math.sqrt(s[j, lay.S_SPACING_ERR_SQ] / steps) for j in range(1, n_vehicles)]
    accel = [math.sqrt(s[j, lay.S_ACC_SQ] / steps) for j in range(1, n_vehicles)]
    ratios = [speed[i + 1] / speed[i] for i in range(len(speed) - 1) if speed[i] > 0]
    thw_min = [float(s[j, lay.S_THW_MIN]) if math.isfinite(s[j, lay.S_THW_MIN]) else None
               for j in range(1, n_vehicles)]

    def share(col: int) -> list[float | None]:  # % of each follower's moving steps
        return [100.0 * float(s[j, col]) / float(s[j, lay.S_N_THW])
                if s[j, lay.S_N_THW] > 0 else None for j in range(1, n_vehicles)]

    below, above = share(lay.S_BELOW), share(lay.S_ABOVE)
    return {
        "speed_error_rms_mps": speed,
        "spacing_error_rms_m": spacing,
        "accel_rms_mps2": accel,
        "thw_min_s": thw_min,  # each follower's lowest time headway while moving
        "below_0.55_pct": below,  # and its time below 0.55 s
        "above_0.75_pct": above,  # and above 0.75 s
        "speed_error_gain": speed[-1] / speed[0] if speed[0] > 0 else None,
        "max_successive_gain": max(ratios) if ratios else None,
        "string_stable": all(r <= 1.0 + 1e-9 for r in ratios),
    }


def severity(run: dict[str, Any], benign: dict[str, Any] | None) -> str:
    """Severity class of a run, relative to the benign run of the same env/seed (see the
    module: ComFASE's classes, with headway, TTC and time-below-0.55 s criteria)."""
    thw = run["thw"]
    min_thw = thw.get("min_s")
    ttc = run.get("min_ttc_s")
    ref_ttc = None if benign is None else benign.get("min_ttc_s")
    excess = 0.0
    if benign is not None and benign is not run:
        below, ref = thw.get("below_pct"), benign["thw"].get("below_pct")
        if below is not None and ref is not None:
            excess = below - ref
    if (run["collision"] or run["peak_decel_mps2"] >= SEVERE_DECEL_MPS2
            or (min_thw is not None and min_thw < SEVERE_THW_S)
            or (ttc is not None and ttc < SEVERE_TTC_S) or excess >= SEVERE_BELOW_PTS):
        return "severe"
    if (run["peak_decel_mps2"] >= BENIGN_DECEL_MPS2
            or (min_thw is not None and min_thw < BENIGN_THW_S)
            or (ttc is not None and ttc < BENIGN_TTC_S
                and not (ref_ttc is not None and ref_ttc < BENIGN_TTC_S))
            or excess > BENIGN_BELOW_PTS):
        return "benign"
    if benign is not None and _indistinguishable(run, benign):
        return "non-effective"
    return "negligible"


def _indistinguishable(run: dict[str, Any], benign: dict[str, Any]) -> bool:
    a, b = run["thw"], benign["thw"]
    if a["min_s"] is None or b["min_s"] is None:
        return a["min_s"] == b["min_s"]
    return (
        abs(a["min_s"] - b["min_s"]) < 0.005
        and abs(a["below_pct"] - b["below_pct"]) < 0.1
        and abs(a["above_pct"] - b["above_pct"]) < 0.1
        and abs(run["peak_decel_mps2"] - benign["peak_decel_mps2"]) < 0.05
        and abs(run["accel_rms_mps2"] - benign["accel_rms_mps2"]) < 0.005
    )
