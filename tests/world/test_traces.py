"""Recorded preceding-vehicle traces: CSV loader, CARMA and NGSIM loaders, specs, and the
packaged subset of the real data sets."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import raccon.data
from raccon.world import traces
from raccon.world.leader import LeaderTrajectory
from raccon.world.traces import (
    CARMA_VEHICLES,
    REAL_SUBSET_FILES,
    RealData,
    accel_from_speed,
    carma_runs,
    list_real_leaders,
    load_carma,
    load_csv_trace,
    load_ngsim,
    moving_average,
    ngsim_lanes,
    open_real_data,
    packaged_real_data,
    parse_lead_trace,
)

REPO = Path(__file__).resolve().parents[2]
REAL_DIR = REPO.parent / "shared" / "data" / "real"
SUBSET_DIR = Path(raccon.data.__file__).resolve().parent / "real"
SCRIPT = REPO / "tools" / "make_real_subsets.py"


@pytest.fixture
def real_dir() -> Path:
    if not REAL_DIR.is_dir():
        pytest.skip(f"real data not available at {REAL_DIR}")
    return REAL_DIR


@pytest.fixture(params=["full", "packaged"])
def source(request: pytest.FixtureRequest) -> Path | None:
    """The full sets (skipped when absent) or None, the packaged subset."""
    if request.param == "packaged":
        return None
    if not REAL_DIR.is_dir():
        pytest.skip(f"real data not available at {REAL_DIR}")
    return REAL_DIR


def write_csv(path: Path, header: str, rows: list[str]) -> Path:
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


@pytest.fixture
def ramp_csv(tmp_path: Path) -> Path:
    """Speed 2 + 0.5 t m/s sampled at 10 Hz, time starting at 5 s, no acceleration column."""
    t = 5.0 + np.arange(21) * 0.1
    rows = [f"{ti:.1f},{2.0 + 0.5 * (ti - 5.0):.4f}" for ti in t]
    return write_csv(tmp_path / "ramp.csv", "time_s,speed_mps", rows)


# --------------------------------------------------------------------------- CSV


def test_csv_ramp_resampled_and_accel_derived(ramp_csv: Path) -> None:
    traj = load_csv_trace(ramp_csv, dt_s=0.01)
    assert isinstance(traj, LeaderTrajectory)
    assert traj.dt_s == 0.01
    assert traj.n_steps == 201  # 0 .. 2.0 s inclusive
    t = traj.time_s
    assert t[0] == 0.0
    np.testing.assert_allclose(traj.speed_mps, 2.0 + 0.5 * t, atol=1e-9)
    # constant acceleration survives central differences and the edge-normalised average
    np.testing.assert_allclose(traj.accel_mps2, 0.5, atol=1e-9)
    # trapezoidal integration of a linear speed is exact
    np.testing.assert_allclose(traj.position_m, 2.0 * t + 0.25 * t**2, atol=1e-9)
    assert traj.source == f"csv:{ramp_csv}"


def test_csv_recorded_accel_is_interpolated(tmp_path: Path) -> None:
    path = write_csv(
        tmp_path / "a.csv",
        "speed_mps,time_s,accel_mps2,comment",
        ["10,0,0,x", "10.5,1,1,y", "11,2,0,z"],
    )
    traj = load_csv_trace(path, dt_s=0.5)
    np.testing.assert_allclose(traj.speed_mps, [10, 10.25, 10.5, 10.75, 11])
    np.testing.assert_allclose(traj.accel_mps2, [0, 0.5, 1, 0.5, 0])


def test_csv_small_negative_speed_is_clipped(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "n.csv", "time_s,speed_mps", ["0,-0.2", "1,1.0"])
    traj = load_csv_trace(path, dt_s=0.5)
    assert traj.speed_mps[0] == 0.0
    assert np.all(traj.speed_mps >= 0)


@pytest.mark.parametrize(
    ("header", "rows", "needle"),
    [
        ("time_s,velocity", ["0,1", "1,2"], "missing column 'speed_mps'"),
        ("t,speed_mps", ["0,1", "1,2"], "missing column 'time_s'"),
        ("time_s,speed_mps", ["0,1", "1,nan"], "not finite"),
        ("time_s,speed_mps", ["0,1", "1,inf"], "not finite"),
        ("time_s,speed_mps", ["0,1", "1,fast"], "not a number"),
        ("time_s,speed_mps,accel_mps2", ["0,1,0", "1,2,nan"], "'accel_mps2'"),
        ("time_s,speed_mps", ["0,1", "1,2", "1,3"], "strictly increasing"),
        ("time_s,speed_mps", ["0,1", "2,2", "1,3"], "line 4"),
        ("time_s,speed_mps", ["0,1", "1,-2"], "negative speed"),
        ("time_s,speed_mps", ["0,1"], "at least 2"),
    ],
)
def test_csv_errors_name_the_problem(
    tmp_path: Path, header: str, rows: list[str], needle: str
) -> None:
    path = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(ValueError, match=needle) as info:
        load_csv_trace(path)
    assert str(path) in str(info.value)


def test_csv_time_error_shows_plain_numbers(tmp_path: Path) -> None:
    path = write_csv(tmp_path / "t.csv", "time_s,speed_mps", ["0,1", "0.1,1", "0.1,2"])
    with pytest.raises(ValueError) as info:
        load_csv_trace(path)
    assert str(info.value) == (f"{path}: time_s must be strictly increasing, but line 4 has "
                               "0.1 after 0.1")  # not np.float64(0.1)


def test_csv_with_a_byte_order_mark_loads(tmp_path: Path) -> None:
    """Spreadsheet programs save "UTF-8 CSV" with a BOM before the header."""
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbftime_s,speed_mps\r\n0,10\r\n1,11\r\n")
    traj = load_csv_trace(path, dt_s=0.5)
    np.testing.assert_allclose(traj.speed_mps, [10, 10.5, 11])


def test_csv_that_is_not_utf8_or_not_csv_names_the_file(tmp_path: Path) -> None:
    path = tmp_path / "latin1.csv"
    path.write_bytes("time_s,speed_mps\n0,1\n1,2\n# \xe9\n".encode("latin-1"))
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: not UTF-8 text"):
        load_csv_trace(path)
    huge = tmp_path / "huge.csv"  # a quoted cell beyond the csv module's field limit
    huge.write_text('time_s,speed_mps\n0,"' + "1" * 200_000 + '"\n1,2\n')
    with pytest.raises(ValueError, match=rf"^{re.escape(str(huge))}: not a readable CSV file"):
        load_csv_trace(huge)


def test_csv_longer_than_24_hours_is_refused_before_allocating(tmp_path: Path) -> None:
    """Two rows, 0 and 1e9 s: resampled at 0.01 s that would be 1e11 samples (745 GiB)."""
    path = write_csv(tmp_path / "long.csv", "time_s,speed_mps", ["0,10", "1e9,10"])
    with pytest.raises(ValueError, match=r"the trace lasts 1e\+09 s; at most 86400 s \(24 h\)"):
        load_csv_trace(path)
    day = write_csv(tmp_path / "day.csv", "time_s,speed_mps", ["0,10", "86400,10"])
    assert load_csv_trace(day, dt_s=0.1).n_steps == 864_001  # 24 h exactly is fine
    with pytest.raises(ValueError, match=rf"would be 86400001 samples; at most "
                                         rf"{traces.MAX_TRACE_SAMPLES} are supported"):
        load_csv_trace(day, dt_s=0.001)


def test_csv_with_too_many_rows_is_refused_while_reading(tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    monkeypatch.setattr(traces, "MAX_TRACE_SAMPLES", 5)
    path = write_csv(tmp_path / "rows.csv", "time_s,speed_mps",
                     [f"{i},1" for i in range(10)])
    with pytest.raises(ValueError, match=r"more than 5 data rows \(line 7\)"):
        load_csv_trace(path)


def test_corrupt_ngsim_file_is_named(tmp_path: Path) -> None:
    folder = tmp_path / "ngsim-i80"
    folder.mkdir()
    path = folder / "ngsim_i80_platoons.npz"
    path.write_bytes(b"\x80\x04 pickled?")  # numpy would say only "pickled data"
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: not a readable NGSIM "
                                         r"\.npz file"):
        load_ngsim(tmp_path, 1)
    np.savez(path, lane1_v=np.zeros((5, 50)))
    path.write_bytes(path.read_bytes()[:120])  # truncated
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: not a readable NGSIM"):
        load_ngsim(RealData(tmp_path), 1)


def test_csv_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        load_csv_trace(tmp_path / "nope.csv")


def test_csv_bad_dt(ramp_csv: Path) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        load_csv_trace(ramp_csv, dt_s=0.0)


def test_moving_average_keeps_constant_and_interior_ramp() -> None:
    np.testing.assert_allclose(moving_average(np.full(10, 3.0), 5), 3.0)
    ramp = np.arange(20.0)
    np.testing.assert_allclose(moving_average(ramp, 5)[2:-2], ramp[2:-2])


def test_accel_from_speed_of_sine() -> None:
    t = np.arange(0.0, 60.0, 0.1)
    speed = 10.0 + np.sin(2 * np.pi * 0.1 * t)
    accel = accel_from_speed(t, speed, 0.1)
    expected = 2 * np.pi * 0.1 * np.cos(2 * np.pi * 0.1 * t)
    # the 0.5 s average barely attenuates 0.1 Hz
    np.testing.assert_allclose(accel[5:-5], expected[5:-5], atol=0.01)


# --------------------------------------------------------------------------- real data


def test_carma_leader(source: Path | None) -> None:
    traj = load_carma(source, 5)
    assert traj.source == "carma:5:leader"
    assert traj.dt_s == 0.01
    assert np.all(np.isfinite(traj.speed_mps)) and np.all(np.isfinite(traj.accel_mps2))
    assert 0.0 <= traj.speed_mps.min() and traj.speed_mps.max() < 30.0
    assert traj.duration_s == pytest.approx(400.0, abs=0.1)
    assert np.all(np.diff(traj.position_m) >= 0)


def test_carma_rows_are_time_sorted(source: Path | None) -> None:
    # run 6 logs rows out of order; unsorted, the wheel speed jumps by 1.8 m/s in 0.1 s
    traj = load_carma(source, 6, dt_s=0.1)
    assert traj.n_steps == 3000
    assert np.max(np.abs(np.diff(traj.speed_mps))) < 1.0


@pytest.mark.parametrize(("run", "vehicle"), [(9, "leader"), (10, "follower4")])
def test_carma_vehicles_without_gps_speed_load(
    source: Path | None, run: int, vehicle: str
) -> None:
    traj = load_carma(source, run, vehicle, dt_s=0.1, accel_source="speed")
    assert traj.source == f"carma:{run}:{vehicle}"
    assert np.all(np.isfinite(traj.speed_mps)) and np.all(np.isfinite(traj.accel_mps2))


def test_carma_errors(real_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown CARMA run 7.*available runs: 5, 6"):
        load_carma(real_dir, 7)
    with pytest.raises(ValueError, match="unknown CARMA vehicle 'follower9'"):
        load_carma(real_dir, 5, "follower9")
    with pytest.raises(ValueError, match="no CARMA files"):
        load_carma(tmp_path, 5)


def test_ngsim_head(real_dir: Path) -> None:
    traj = load_ngsim(real_dir, 1, dt_s=0.1)
    with np.load(real_dir / "ngsim-i80" / "ngsim_i80_platoons.npz") as z:
        v = z["lane1_v"][4]
        a = z["lane1_a"][4]
    assert traj.source == "ngsim:1:4"
    np.testing.assert_allclose(traj.speed_mps, v)
    np.testing.assert_allclose(traj.accel_mps2, a)


def test_ngsim_errors(real_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown NGSIM lane 9.*available lanes: 1, 2, 3, 4"):
        load_ngsim(real_dir, 9)
    with pytest.raises(ValueError, match="row must be an integer in 0..4"):
        load_ngsim(real_dir, 1, row=5)
    with pytest.raises(ValueError, match="does not exist"):
        load_ngsim(tmp_path, 1)


def test_parse_lead_trace(source: Path | None, ramp_csv: Path) -> None:
    assert parse_lead_trace("carma:5", source).source == "carma:5:leader"
    assert parse_lead_trace("carma:5:follower2", source).source == "carma:5:follower2"
    assert parse_lead_trace("ngsim:2", source).source == "ngsim:2:4"
    assert parse_lead_trace("ngsim:2:1", source, dt_s=0.1).source == "ngsim:2:1"
    assert parse_lead_trace(str(ramp_csv), source).source == f"csv:{ramp_csv}"
    with pytest.raises(ValueError, match="run 'x' is not an integer"):
        parse_lead_trace("carma:x", source)
    with pytest.raises(ValueError, match=r"expected ngsim:LANE\[:ROW\]"):
        parse_lead_trace("ngsim:1:2:3", source)


def test_parse_lead_trace_without_real_dir_reads_the_packaged_subset(ramp_csv: Path) -> None:
    assert parse_lead_trace(str(ramp_csv), None).n_steps == 201
    assert parse_lead_trace("carma:5").source == "carma:5:leader"
    assert parse_lead_trace("carma:13:follower4", None).source == "carma:13:follower4"
    # 419 (lane 2, row 3) is a valid trajectory: only its gap to 402 is left out
    assert parse_lead_trace("ngsim:2:3", None, dt_s=0.1).n_steps == 369
    with pytest.raises(ValueError, match="packaged subset.*available runs: 5, 6.*--real DIR"):
        parse_lead_trace("carma:7", None)
    with pytest.raises(ValueError, match="unknown NGSIM lane 9 in the packaged subset"):
        parse_lead_trace("ngsim:9", None)


def test_list_real_leaders(source: Path | None) -> None:
    leaders = list_real_leaders(source, dt_s=0.1)
    names = [name for name, _ in leaders]
    assert names == [
        *(f"carma:{r}:leader" for r in (5, 6, 9, 10, 12, 13)),
        *(f"ngsim:{lane}:4" for lane in (1, 2, 3, 4)),
    ]
    assert all(traj.source == name for name, traj in leaders)
    assert len(list_real_leaders(source, dt_s=0.1, include_preceding=True)) == 6 * 4 + 4 * 4


def test_list_real_leaders_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="does not exist"):
        list_real_leaders(tmp_path / "missing")
    with pytest.raises(ValueError, match="no real traces"):
        list_real_leaders(tmp_path)


# --------------------------------------------------------------------------- packaged subset


def test_packaged_subset_loads() -> None:
    data = packaged_real_data()
    assert data.packaged and "packaged subset" in data.describe()
    assert open_real_data(None) is data and open_real_data(data) is data
    assert carma_runs() == [5, 6, 9, 10, 12, 13] == data.carma_runs()
    assert ngsim_lanes() == [1, 2, 3, 4]
    run = data.carma(5)
    assert run.time_s.shape == (4000,) and np.all(np.diff(run.time_s) > 0)
    for field in (run.speed_mps, run.accel_mps2, run.radar1_m):
        assert field.shape == (len(CARMA_VEHICLES), 4000) and field.dtype == np.float64
        assert not field.flags.writeable
    platoon = data.ngsim(2)
    assert platoon.speed_mps.shape == platoon.spacing_m.shape == (5, 369)
    assert list(platoon.vehicle_ids) == [444, 439, 432, 419, 402]


def test_packaged_subset_leaves_the_cut_in_pair_out() -> None:
    for lane in ngsim_lanes():
        spacing = packaged_real_data().ngsim(lane).spacing_m
        missing = [j for j in range(5) if np.isnan(spacing[j]).any()]
        assert missing == ([3] if lane == 2 else []), lane  # lane 2: 419 follows 402
        assert np.isfinite(packaged_real_data().ngsim(lane).speed_mps).all()


def test_packaged_subset_is_small_and_documented() -> None:
    files = sorted(p.name for p in SUBSET_DIR.iterdir())
    assert files == sorted([*REAL_SUBSET_FILES, "SOURCES.md"])
    assert sum(p.stat().st_size for p in SUBSET_DIR.iterdir()) < 2_000_000
    text = (SUBSET_DIR / "SOURCES.md").read_text()
    for needle in ("doi:10.21949/1503647", "Tiernan et al. 2019", "licit-lab/vrt_analysis",
                   "NGSIM", "I-80 Emeryville", "DongChen06/NGSIM_DATA_PROCESSING",
                   "419 follows 402", "tools/make_real_subsets.py", "US government works"):
        assert needle in text, needle
    for name in REAL_SUBSET_FILES:  # the documented hashes are those of the shipped files
        digest = hashlib.sha256((SUBSET_DIR / name).read_bytes()).hexdigest()
        assert re.search(rf"\| {re.escape(name)} \| \d+ \| `{digest}` \|", text), name
    for name in ("data5.csv", "data13.csv", "ngsim_i80_platoons.npz"):
        assert re.search(rf"{re.escape(name)} \| \d+ \| `[0-9a-f]{{64}}`", text), name
    with np.load(SUBSET_DIR / REAL_SUBSET_FILES[0]) as z:
        prov = json.loads(z["provenance"].item())
    assert prov["derived_by"] == "tools/make_real_subsets.py"
    assert set(prov["sources"]) == {f"carma/data{r}.csv" for r in carma_runs()}


def test_packaged_subset_equals_the_full_set(real_dir: Path) -> None:
    full, packaged = RealData(real_dir), packaged_real_data()
    assert full.carma_runs() == packaged.carma_runs()
    for run in full.carma_runs():
        a, b = full.carma(run), packaged.carma(run)
        for name in ("time_s", "speed_mps", "accel_mps2", "radar1_m"):
            x, y = getattr(a, name), getattr(b, name)
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (run, name)
    assert full.ngsim_lanes() == packaged.ngsim_lanes()
    for lane in full.ngsim_lanes():
        a2, b2 = full.ngsim(lane), packaged.ngsim(lane)
        for name in ("speed_mps", "accel_mps2", "spacing_m", "vehicle_ids", "frames"):
            assert getattr(a2, name).tobytes() == getattr(b2, name).tobytes(), (lane, name)
    for (n1, t1), (n2, t2) in zip(
        list_real_leaders(real_dir, include_preceding=True),
        list_real_leaders(None, include_preceding=True),
        strict=True,
    ):
        assert n1 == n2
        np.testing.assert_array_equal(t1.speed_mps, t2.speed_mps)
        np.testing.assert_array_equal(t1.accel_mps2, t2.accel_mps2)


def test_subset_script_is_deterministic_and_up_to_date(real_dir: Path, tmp_path: Path) -> None:
    outs = []
    for k in range(2):
        out = tmp_path / f"out{k}"
        subprocess.run([sys.executable, str(SCRIPT), "--real", str(real_dir), "--out", str(out)],
                       check=True, capture_output=True)
        outs.append({p.name: p.read_bytes() for p in out.iterdir()})
    assert outs[0] == outs[1]
    assert outs[0] == {p.name: p.read_bytes() for p in SUBSET_DIR.iterdir()}
    check = subprocess.run([sys.executable, str(SCRIPT), "--real", str(real_dir), "--check"],
                           capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_missing_packaged_subset_says_so(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(traces, "REAL_SUBSET_FOLDER", "no-such-folder")
    with pytest.raises(ValueError, match="packaged real-data subset.*missing.*--real DIR"):
        RealData().carma_runs()
