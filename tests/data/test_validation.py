"""Data validation: statistics on known signals, comparison, report files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from raccon.data.validation import (
    SPEED_REGIMES,
    compare,
    findings,
    run_validation,
    trace_family,
    trajectory_stats,
    write_validation_report,
)
from raccon.world.environments import ENVIRONMENTS
from raccon.world.leader import LeaderTrajectory, generate_leader

REAL_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "real"


def make_traj(
    accel_mps2: np.ndarray, dt_s: float, v0_mps: float = 15.0, source: str = "test"
) -> LeaderTrajectory:
    """A consistent trajectory from an acceleration profile (speed floored at 0)."""
    speed = np.maximum(v0_mps + np.cumsum(accel_mps2) * dt_s, 0.0)
    position = np.cumsum(speed) * dt_s
    return LeaderTrajectory(dt_s, speed, np.asarray(accel_mps2, dtype=float), position, source)


def sine_traj(freq_hz: float, amp_mps2: float, dt_s: float, duration_s: float = 300.0):
    t = np.arange(int(round(duration_s / dt_s))) * dt_s
    return make_traj(amp_mps2 * np.sin(2 * np.pi * freq_hz * t), dt_s, source="sine")


def test_constant_acceleration_has_zero_jerk() -> None:
    traj = make_traj(np.full(6000, 0.5), 0.01, v0_mps=1.0)
    st = trajectory_stats(traj)
    assert st["n_samples"] == 600  # 60 s at the common 10 Hz
    assert st["accel_mean_mps2"] == pytest.approx(0.5)
    assert st["accel_std_mps2"] == pytest.approx(0.0, abs=1e-12)
    assert st["jerk_std_mps3"] == pytest.approx(0.0, abs=1e-9)
    assert st["abs_jerk_p99_mps3"] == pytest.approx(0.0, abs=1e-9)
    assert st["frac_abs_accel_gt_1"] == 0.0
    assert st["stop_frac"] == 0.0
    assert st["hard_decel_per_h"] == 0.0
    assert st["source"] == "test"


def test_sine_psd_peaks_at_its_frequency() -> None:
    st = trajectory_stats(sine_traj(0.25, 0.8, 0.01))
    freq = np.asarray(st["psd_freq_hz"])
    psd = np.asarray(st["psd_accel_mps2_sq_per_hz"])
    df = freq[1] - freq[0]
    assert abs(freq[np.argmax(psd)] - 0.25) <= df
    assert st["psd_centroid_hz"] == pytest.approx(0.25, abs=0.03)
    assert st["psd_low_share"] < 0.01
    assert st["accel_std_mps2"] == pytest.approx(0.8 / math.sqrt(2), rel=0.01)
    # jerk amplitude 2 pi f A, barely attenuated by the 0.5 s average at 0.25 Hz
    assert st["jerk_std_mps3"] == pytest.approx(2 * np.pi * 0.25 * 0.8 / math.sqrt(2), rel=0.05)


def test_jerk_is_comparable_across_sampling_rates() -> None:
    fast = trajectory_stats(sine_traj(0.3, 1.0, 0.01))
    slow = trajectory_stats(sine_traj(0.3, 1.0, 0.1))
    assert fast["jerk_std_mps3"] == pytest.approx(slow["jerk_std_mps3"], rel=0.02)
    assert fast["psd_centroid_hz"] == pytest.approx(slow["psd_centroid_hz"], abs=0.01)


def test_stop_fraction_and_thresholds() -> None:
    # brake from 7.5 m/s to rest in 3 s, rest 3 s, pull away for 4 s (10 Hz)
    accel = np.concatenate([np.full(30, -2.5), np.zeros(30), np.full(40, 1.5)])
    traj = make_traj(accel, 0.1, v0_mps=7.5)
    st = trajectory_stats(traj)
    assert st["frac_abs_accel_gt_1"] == pytest.approx(0.7)
    assert st["frac_abs_accel_gt_2"] == pytest.approx(0.3)
    assert st["frac_abs_accel_gt_3"] == 0.0
    assert st["stop_frac"] == pytest.approx(np.mean(traj.speed_mps < 0.5))
    assert 0.3 <= st["stop_frac"] <= 0.4


def test_trace_family() -> None:
    assert trace_family("generator:city-day-clear") == "generator:city"
    assert trace_family("carma:5:leader") == "carma"
    assert trace_family("ngsim:2:4") == "ngsim"
    assert trace_family("plain") == "plain"


def test_compare_identical_groups_have_zero_ks() -> None:
    rng = np.random.default_rng(1)
    a = [(f"x:{i}", make_traj(rng.normal(0, 0.3, 3000), 0.1, 20.0)) for i in range(2)]
    out = compare(a, a)
    assert out["ks"]["accel"] == pytest.approx(0.0)
    assert out["ks"]["jerk"] == pytest.approx(0.0)
    assert set(out["per_trace"]["synthetic"]) == {"x:0", "x:1"}
    assert out["groups"]["synthetic"]["n_samples"] == out["groups"]["real"]["n_samples"]
    assert set(out["regimes"]) == {r.name for r in SPEED_REGIMES}


def test_compare_separates_different_driving() -> None:
    rng = np.random.default_rng(2)
    calm = [("generator:highway-x", make_traj(rng.normal(0, 0.1, 6000), 0.1, 22.0))]
    wild = [("carma:1:leader", make_traj(rng.normal(0, 1.0, 6000), 0.1, 22.0))]
    out = compare(calm, wild)
    hw = out["regimes"]["highway"]
    assert hw["ks"]["accel"] > 0.3  # N(0, 0.1) vs N(0, 1): D = 0.40
    assert hw["synthetic"]["accel_std_mps2"] < hw["real"]["accel_std_mps2"]
    # no NGSIM and no city traces: the congested regime is empty on both sides
    assert out["regimes"]["congested"]["ks"]["accel"] is None
    text = findings(out)
    assert any("highway" in f and "acceleration std" in f for f in text)
    assert any("congested" in f and "too few samples" in f for f in text)


def test_compare_needs_both_sides() -> None:
    with pytest.raises(ValueError, match="at least one"):
        compare([], [("a", make_traj(np.zeros(100), 0.1))])


def _small_synthetic(minutes: float = 1.0) -> list[tuple[str, LeaderTrajectory]]:
    out = []
    for name in ("highway-day-clear", "city-day-clear"):
        env = ENVIRONMENTS[name]
        rng = np.random.default_rng(np.random.SeedSequence([0, env.index, 1]))
        traj = generate_leader(env, minutes * 60.0, rng)
        out.append((traj.source, traj))
    return out


FILES = (
    "validation.md",
    "validation.json",
    "validation_accel_traces.png",
    "validation_distributions.png",
    "validation_psd.png",
    "validation_speed_accel.png",
)


def test_write_report_without_real_files(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    real = [
        ("carma:1:leader", make_traj(rng.normal(0, 0.3, 1200), 0.1, 20.0)),
        ("ngsim:1:4", make_traj(rng.normal(0, 0.8, 400), 0.1, 8.0)),
    ]
    md = write_validation_report(tmp_path / "out", _small_synthetic(), real)
    assert md == tmp_path / "out" / "validation.md"
    for name in FILES:
        assert (tmp_path / "out" / name).stat().st_size > 0
    text = md.read_text()
    assert "## Speed-matched regimes" in text and "unlike real driving" in text
    data = json.loads((tmp_path / "out" / "validation.json").read_text())
    assert set(data["regimes"]) == {"highway", "congested", "moving"}
    assert "psd_freq_hz" not in data["per_trace"]["real"]["carma:1:leader"]


def test_run_validation_on_real_data(tmp_path: Path) -> None:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real data not available at {REAL_DIR}")
    envs = [ENVIRONMENTS["highway-day-clear"], "city-night-rainy"]
    md = run_validation(REAL_DIR, tmp_path, envs=envs, minutes=1.0)
    for name in FILES:
        assert (tmp_path / name).is_file()
    data = json.loads((tmp_path / "validation.json").read_text())
    assert set(data["per_trace"]["synthetic"]) == {
        "generator:highway-day-clear",
        "generator:city-night-rainy",
    }
    assert "carma:5:leader" in data["per_trace"]["real"]
    assert "sensitivity" in data
    assert "Sensitivity" in md.read_text()


def _packaged_run(out: Path, minutes: float = 1.0) -> dict:
    envs = [ENVIRONMENTS["highway-day-clear"], "city-night-rainy"]
    run_validation(None, out, envs=envs, minutes=minutes)
    return json.loads((out / "validation.json").read_text())


def test_run_validation_from_the_packaged_subset(tmp_path: Path) -> None:
    data = _packaged_run(tmp_path)
    for name in FILES:
        assert (tmp_path / name).stat().st_size > 0
    assert "packaged subset" in data["real_source"]
    assert "packaged subset" in (tmp_path / "validation.md").read_text()
    assert set(data["per_trace"]["real"]) == {
        *(f"carma:{r}:leader" for r in (5, 6, 9, 10, 12, 13)),
        *(f"ngsim:{lane}:4" for lane in (1, 2, 3, 4)),
    }
    for regime in ("highway", "congested", "moving"):
        block = data["regimes"][regime]
        for key in ("accel_std_mps2", "abs_jerk_p99_mps3", "psd_centroid_hz", "stop_frac"):
            assert math.isfinite(block["real"][key]), (regime, key)
        assert 0.0 <= block["ks"]["accel"] <= 1.0
    assert data["regimes"]["highway"]["real"]["n_traces"] == 6  # CARMA
    assert data["regimes"]["congested"]["real"]["n_traces"] == 4  # NGSIM
    assert set(data["sensitivity"]) == {"highway", "congested", "moving"}


def test_packaged_subset_validation_equals_the_full_set(tmp_path: Path) -> None:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real data not available at {REAL_DIR}")
    packaged = _packaged_run(tmp_path / "packaged")
    envs = [ENVIRONMENTS["highway-day-clear"], "city-night-rainy"]
    run_validation(REAL_DIR, tmp_path / "full", envs=envs, minutes=1.0)
    full = json.loads((tmp_path / "full" / "validation.json").read_text())
    assert full.pop("real_source") == str(REAL_DIR)
    packaged.pop("real_source")
    assert packaged == full  # a lossless subset: every statistic identical
    for name in FILES[2:]:  # and the figures, byte for byte
        assert (tmp_path / "packaged" / name).read_bytes() == (
            tmp_path / "full" / name
        ).read_bytes()


def test_validation_experiment_runs_without_real_dir(tmp_path: Path) -> None:
    from raccon.experiments.base import ExperimentContext
    from raccon.experiments.closed_loop import run_validation as experiment

    ctx = ExperimentContext(out_dir=tmp_path, data_dir=tmp_path, model_dir=tmp_path,
                            envs=[ENVIRONMENTS["suburban-day-clear"]], quick=True)
    res = experiment(ctx)
    assert res.skipped is None
    assert "packaged subset" in res.summary and "raccon/data/real" in res.summary
    assert res.tables and res.tables[0].rows
    assert len(res.figures) == 4


def test_run_validation_missing_or_empty_real_dir(tmp_path: Path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(ValueError, match=str(missing)):
        run_validation(missing, tmp_path / "out", minutes=0.1)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="empty"):
        run_validation(empty, tmp_path / "out", minutes=0.1)
