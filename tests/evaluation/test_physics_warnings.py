"""Lead traces that brake harder than the road allows are reported (warning + results field)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import cast

import numpy as np
import pytest

from raccon.evaluation.campaign import (
    D_MAX_TOLERANCE_MPS2,
    PhysicsWarning,
    check_lead_physics,
    check_lead_reports,
    peak_deceleration,
    run_campaign,
    running_median,
)
from raccon.world.environments import ENVIRONMENTS
from raccon.world.leader import LeaderTrajectory

DRY = ENVIRONMENTS["highway-day-clear"]
RAINY = ENVIRONMENTS["highway-day-rainy"]
SNOWY = ENVIRONMENTS["highway-day-snowy"]
DT = 0.01


def _stop_trace(decel: float, total_s: float = 70.0, t0: float = 30.0, v0: float = 25.0,
                source: str = "test:dry-stop") -> LeaderTrajectory:
    """Cruise at ``v0``, then brake at ``decel`` to a standstill at ``t0``."""
    t = np.arange(int(round(total_s / DT))) * DT
    a = np.where((t >= t0) & (t < t0 + v0 / decel), -decel, 0.0)
    v = np.maximum(0.0, v0 + np.cumsum(a) * DT)
    a = np.r_[np.diff(v) / DT, 0.0]
    return LeaderTrajectory(DT, v, a, 200.0 + np.cumsum(v) * DT, source)


def test_dry_road_stop_exceeds_the_rainy_limit_only() -> None:
    lead = _stop_trace(DRY.d_max_mps2)
    peak, at, basis = peak_deceleration(lead)
    assert basis in ("speed", "acceleration")
    assert peak == pytest.approx(DRY.d_max_mps2, rel=1e-6)
    assert 30.0 <= at <= 30.0 + 25.0 / DRY.d_max_mps2
    assert RAINY.d_max_mps2 < peak  # 4.86 < 7.95 m/s^2
    with pytest.warns(PhysicsWarning, match=r"lead trace 'test:dry-stop' brakes at 7\.95 "
                                            r"m/s\^2 .*highway-day-rainy \(d_max 4\.86\)"):
        records = check_lead_physics(lead, [DRY, RAINY])
    assert records == [{"trace": "test:dry-stop", "env": "highway-day-rainy",
                        "peak_decel_mps2": round(peak, 3), "d_max_mps2": round(RAINY.d_max_mps2, 3),
                        "at_s": round(at, 2), "basis": basis}]


def test_no_lead_or_a_feasible_lead_is_silent() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", PhysicsWarning)
        assert check_lead_physics(None, list(ENVIRONMENTS.values())) == []
        # braking exactly at the road's limit is feasible
        assert check_lead_physics(_stop_trace(RAINY.d_max_mps2), [DRY, RAINY]) == []
        assert check_lead_physics(
            _stop_trace(RAINY.d_max_mps2 + 0.5 * D_MAX_TOLERANCE_MPS2), [RAINY]) == []
    assert check_lead_physics(_stop_trace(RAINY.d_max_mps2 + 0.2), [RAINY], warn=False)


def test_braking_after_the_drive_does_not_count() -> None:
    lead = _stop_trace(DRY.d_max_mps2, t0=50.0)
    assert peak_deceleration(lead, duration_s=45.0) == (0.0, 0.0, "none")
    assert check_lead_physics(lead, [RAINY], 45.0, warn=False) == []
    assert check_lead_physics(lead, [RAINY], 60.0, warn=False)


def test_single_noisy_samples_do_not_trigger() -> None:
    rng = np.random.default_rng(3)
    n = 6000
    v = np.full(n, 20.0) + rng.normal(0.0, 0.005, n)
    a = rng.normal(0.0, 0.3, n)
    a[[1000, 2500, 4000]] = -15.0  # isolated spikes, 0.01 s each
    a[3000:3010] = -12.0  # one 10 Hz sample resampled to 0.01 s
    trace = SimpleNamespace(dt_s=DT, speed_mps=v, accel_mps2=a, source="test:noisy")
    peak = peak_deceleration(trace).decel_mps2
    assert peak < SNOWY.d_max_mps2  # 2.65 m/s^2: not even the snowy road is exceeded
    assert check_lead_physics(cast(LeaderTrajectory, trace), list(ENVIRONMENTS.values()),
                              warn=False) == []


def test_sustained_braking_in_a_native_10_hz_trace() -> None:
    """A 0.1 s trace (CARMA/NGSIM rate) without acceleration: the speed is differentiated."""
    dt = 0.1
    t = np.arange(600) * dt
    v = np.where(t < 20.0, 25.0, np.maximum(0.0, 25.0 - 6.0 * (t - 20.0)))
    v[100] = 35.0  # a glitch: one sample 10 m/s too fast
    trace = SimpleNamespace(dt_s=dt, speed_mps=v, source="test:speed-only")
    peak, at, basis = peak_deceleration(trace)
    assert basis == "speed"
    assert peak == pytest.approx(6.0, abs=0.05)
    assert 20.0 <= at <= 20.0 + 25.0 / 6.0
    records = check_lead_physics(cast(LeaderTrajectory, trace), [DRY, RAINY, SNOWY],
                                 warn=False)
    assert [r["env"] for r in records] == ["highway-day-rainy", "highway-day-snowy"]


def test_recorded_acceleration_that_hides_braking_is_not_trusted() -> None:
    lead = _stop_trace(DRY.d_max_mps2)
    hidden = SimpleNamespace(dt_s=DT, speed_mps=lead.speed_mps,
                             accel_mps2=np.zeros_like(lead.speed_mps), source="test:hidden")
    peak = peak_deceleration(hidden)
    assert peak.decel_mps2 == pytest.approx(DRY.d_max_mps2, rel=1e-3)
    assert peak.basis == "speed"


def test_nan_samples_are_ignored() -> None:
    lead = _stop_trace(RAINY.d_max_mps2 + 1.0)
    a = lead.accel_mps2.copy()
    a[::7] = np.nan
    trace = SimpleNamespace(dt_s=DT, speed_mps=lead.speed_mps, accel_mps2=a, source="x")
    assert peak_deceleration(trace)[0] == pytest.approx(RAINY.d_max_mps2 + 1.0, rel=1e-3)
    assert np.isnan(running_median(np.full(5, np.nan), 3)).all()
    assert running_median(np.array([0.0, 0.0, 9.0, 0.0, 0.0]), 3).tolist() == [0.0] * 5


@pytest.mark.parametrize("where", ["first", "last"])
def test_a_glitch_in_an_end_sample_is_not_sustained_braking(where: str) -> None:
    """Speed 11, 10, 10, ... m/s at 10 Hz differentiates to -10 m/s^2 at t = 0; padding the
    median's window with the end value made it count, flagged in all 24 environments."""
    v = np.full(600, 10.0)
    if where == "first":
        v[0] = 11.0
    else:
        v[-1] = 9.0  # ... 10, 10, 9: -10 m/s^2 in the last sample
    trace = SimpleNamespace(dt_s=0.1, speed_mps=v, source=f"test:{where}-glitch")
    assert peak_deceleration(trace).decel_mps2 < 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error", PhysicsWarning)
        assert check_lead_physics(cast(LeaderTrajectory, trace),
                                  list(ENVIRONMENTS.values())) == []
    # resampled to the world's 0.01 s (the glitch then spans 10 samples) it still drops out
    fine = SimpleNamespace(dt_s=DT, speed_mps=np.repeat(v, 10), source="test:fine")
    assert peak_deceleration(fine).decel_mps2 < 0.5


@pytest.mark.parametrize("where", ["start", "end"])
def test_sustained_hard_braking_at_a_trace_edge_is_still_flagged(where: str) -> None:
    """A 2 s stop at 9 m/s^2 that starts the trace, or that the trace ends in."""
    dt = 0.1
    n = 600
    v = np.full(n, 18.0)
    ramp = np.maximum(0.0, 18.0 - 9.0 * np.arange(21) * dt)  # 18 -> 0 m/s in 2 s
    if where == "start":
        v[:21] = ramp
        v[21:] = 0.0
    else:
        v[-21:] = ramp
    trace = SimpleNamespace(dt_s=dt, speed_mps=v, source=f"test:stop-at-{where}")
    peak, at, basis = peak_deceleration(trace)
    assert basis == "speed" and peak == pytest.approx(9.0, abs=0.05)
    assert peak > DRY.d_max_mps2 + D_MAX_TOLERANCE_MPS2  # beyond even the dry road
    if where == "start":
        assert 0.0 < at <= 2.0  # the centre of the first full window, not sample 0
    else:
        assert n * dt - 2.1 <= at < n * dt
    records = check_lead_physics(cast(LeaderTrajectory, trace), [DRY, RAINY, SNOWY],
                                 warn=False)
    assert [r["env"] for r in records] == ["highway-day-clear", "highway-day-rainy",
                                           "highway-day-snowy"]


def test_running_median_takes_full_windows_only() -> None:
    x = np.array([-10.0, -5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    # edge padding gave [-10, -5, ...]: two glitched samples out of three at the start
    assert running_median(x, 5).tolist() == [0.0] * 8
    ramp = np.arange(10.0)
    assert running_median(ramp, 5).tolist() == [2, 2, 2, 3, 4, 5, 6, 7, 7, 7]
    assert running_median(np.array([1.0, 5.0, 2.0]), 5).tolist() == [2.0] * 3  # one window


def test_packaged_real_traces_are_flagged_only_where_they_brake_too_hard() -> None:
    """ngsim:2 (lane 2's head) starts with its speed falling 3.3 -> 0.6 m/s in 0.3 s: 5.2
    m/s^2 over the median window, beyond wet and snowy roads; the old edge padding turned
    the first sample's -12 m/s^2 into a dry-road violation at t = 0."""
    from raccon.world.traces import load_ngsim

    lead = load_ngsim(None, 2, dt_s=DT)
    peak, at, _ = peak_deceleration(lead)
    assert peak == pytest.approx(5.21, abs=0.05) and 0.0 < at < 0.5
    flagged = {r["env"] for r in check_lead_physics(lead, list(ENVIRONMENTS.values()),
                                                    warn=False)}
    assert flagged == {e.name for e in ENVIRONMENTS.values()
                       if e.weather in ("rainy", "snowy")}


def test_run_campaign_reports_the_impossible_trace(tmp_path: Path) -> None:
    lead = _stop_trace(DRY.d_max_mps2)
    with pytest.warns(PhysicsWarning, match="highway-day-rainy") as caught:
        res = run_campaign(None, [DRY, RAINY], "naive_cacc", duration_s=60.0, lead=lead,
                           out_dir=tmp_path, traces=False)
    assert len([w for w in caught if w.category is PhysicsWarning]) == 1
    assert caught[0].filename == __file__  # points at the caller of run_campaign
    expected = [{"trace": "test:dry-stop", "env": "highway-day-rainy",
                 "peak_decel_mps2": round(DRY.d_max_mps2, 3),
                 "d_max_mps2": round(RAINY.d_max_mps2, 3),
                 "at_s": pytest.approx(30.5, abs=3.0), "basis": "speed"}]
    assert res["physics_warnings"] == expected
    written = json.loads((tmp_path / "results.json").read_text())
    assert written["physics_warnings"] == expected
    by_env = {r["env"]: r for r in written["runs"]}
    assert by_env["highway-day-rainy"]["lead_exceeds_d_max"] is True
    assert by_env["highway-day-clear"]["lead_exceeds_d_max"] is False
    # why it matters: even the benign run collides where the road cannot match the trace
    assert by_env["highway-day-rainy"]["collision"]
    assert not by_env["highway-day-clear"]["collision"]


def test_run_campaign_without_a_lead_has_no_physics_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", PhysicsWarning)
        res = run_campaign(None, [RAINY], "naive_cacc", duration_s=20.0, traces=False)
    assert res["physics_warnings"] == []
    assert [r["lead_exceeds_d_max"] for r in res["runs"]] == [False]


def _accelerating(report_sign: float, total_s: float = 40.0) -> LeaderTrajectory:
    """Speed up at 1 m/s^2 and brake at 1 m/s^2 in turns (5 s each), reporting
    ``report_sign`` times the true acceleration for the first 10 s."""
    t = np.arange(int(round(total_s / DT))) * DT
    a = np.where((t // 5) % 2 == 0, 1.0, -1.0)
    v = 10.0 + np.cumsum(a) * DT
    reported = np.where(t < 10.0, report_sign * a, a)
    return LeaderTrajectory(DT, v, reported, 50.0 + np.cumsum(v) * DT, "test:report")


def test_a_leader_reporting_the_opposite_of_its_motion_is_named() -> None:
    """A sender whose reported acceleration has the wrong sign a quarter of the time is a
    faulty sender, and said so; one that reports its motion, or reports nothing, is not."""
    assert check_lead_reports(_accelerating(1.0)) is None
    assert check_lead_reports(None) is None
    rec = check_lead_reports(_accelerating(-1.0))
    assert rec is not None and rec["trace"] == "test:report"
    assert 20.0 < rec["opposite_sign_pct"] < 30.0  # 10 s of 40, less the turns' windows
    assert rec["rms_mps2"] > 0.5
    assert check_lead_reports(_accelerating(-1.0), duration_s=8.0)["opposite_sign_pct"] > 90
    assert check_lead_reports(_accelerating(-1.0).__class__(
        DT, np.full(100, 5.0), None, np.arange(100) * 0.05, "x")) is None  # no report


def test_the_real_leaders_with_faulty_reports_are_carma_13s_leader_and_follower1() -> None:
    from raccon.world.traces import list_real_leaders

    named = {rec["trace"] for _, tr in list_real_leaders(None, dt_s=0.1, include_preceding=True)
             if (rec := check_lead_reports(tr)) is not None}
    assert named == {"carma:13:leader", "carma:13:follower1"}
