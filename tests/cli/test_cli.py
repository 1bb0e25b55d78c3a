"""The command line: commands run end to end and bad input gets a clear error, no traceback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from raccon.cli import main

CAMPAIGN = """
attacks:
  - {name: ramp, operation: mutation, frequency: continuous, start_s: 5,
     bias: {kind: linear, b: 0.5}, mechanism: falsification}
  - {name: jam, operation: delivery_prevention, frequency: cluster, start_s: 5, period_s: 10,
     duration_s: 2, mechanism: jamming}
"""


def test_envs_lists_24(capsys) -> None:
    assert main(["envs", "--json"]) == 0
    envs = json.loads(capsys.readouterr().out)
    assert len(envs) == 24
    assert {"highway-day-windy", "city-night-snowy"} <= {e["name"] for e in envs}


def test_simulate_writes_results_traces_and_plots(tmp_path: Path, capsys) -> None:
    camp = tmp_path / "c.yaml"
    camp.write_text(CAMPAIGN)
    out = tmp_path / "out"
    rc = main(["simulate", "--env", "highway-day-clear,city-day-rainy", "--attacks", str(camp),
               "--minutes", "0.5", "--out", str(out), "--seed", "2", "--lag-s", "0.2"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    runs = res["runs"]
    assert len(runs) == 6
    assert {r["attack"] for r in runs} == {"benign", "ramp", "jam"}
    for r in runs:
        assert set(r) >= {"attack", "strategy", "env", "seed", "thw", "thw_attack", "collision",
                          "collision_time_s", "min_ttc_s", "accel_rms_mps2", "jerk_rms_mps3",
                          "severity", "string_gain"}
        assert set(r["thw"]) >= {"below_pct", "band_pct", "above_pct", "min_s", "max_s",
                                 "mean_s"}
        assert (out / r["trace"]).is_file() and (out / r["plot"]).is_file()
        assert r["seed"] == 2
    assert res["world"]["vehicle"]["lag_s"] == 0.2
    assert "ramp" in capsys.readouterr().out


def test_simulate_platoon_reports_string_gain(tmp_path: Path) -> None:
    out = tmp_path / "p"
    assert main(["simulate", "--minutes", "0.5", "--platoon", "4", "--no-traces",
                 "--out", str(out)]) == 0
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert run["string_gain"] is not None and len(run["string"]["speed_error_rms_mps"]) == 3
    assert not (out / "traces").exists()


def test_simulate_behind_a_csv_trace(tmp_path: Path) -> None:
    csv = tmp_path / "lead.csv"
    rows = ["time_s,speed_mps"] + [f"{0.1 * i:.1f},{20 + (i % 50) * 0.02:.3f}" for i in range(700)]
    csv.write_text("\n".join(rows))
    out = tmp_path / "o"
    assert main(["simulate", "--lead-trace", str(csv), "--minutes", "5", "--no-traces",
                 "--out", str(out)]) == 0
    run = json.loads((out / "results.json").read_text())["runs"][0]
    assert run["lead"].endswith("lead.csv") or "csv" in run["lead"]
    assert run["simulated_s"] < 70  # limited by the trace, not the 5 minutes asked


@pytest.mark.parametrize(("content", "message"), [
    ("attacks:\n  - {name: a, operation: mutation, frequency: continuous, mechanism: mitm, "
     "bias: {kind: constant, b: 1}, colour: red}", "unknown field 'colour'"),
    ("attacks:\n  - {name: a, operation: mutation, frequency: cluster, mechanism: mitm, "
     "bias: {kind: constant, b: 1}}", "needs period_s"),
    ("attacks: [", "not valid YAML"),
])
def test_bad_campaign_is_a_clear_error(tmp_path: Path, capsys, content: str, message: str
                                       ) -> None:
    camp = tmp_path / "bad.yaml"
    camp.write_text(content)
    rc = main(["simulate", "--attacks", str(camp), "--minutes", "0.1", "--out",
               str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert "Traceback" not in err


def test_bad_options_are_clear_errors(tmp_path: Path, capsys) -> None:
    assert main(["simulate", "--env", "moon-day-clear", "--out", str(tmp_path)]) == 2
    assert "unknown environment 'moon-day-clear'" in capsys.readouterr().err
    assert main(["simulate", "--lag-s", "0.9", "--out", str(tmp_path)]) == 2
    assert "loses stability" in capsys.readouterr().err
    assert main(["simulate", "--lead-trace", "carma:4", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "run 4" in err and "5, 6, 9, 10, 12, 13" in err
    assert "--real" in err  # the packaged subset lacks it: where to find fuller sets
    assert main(["simulate", "--attacks", "builtin:nope", "--out", str(tmp_path)]) == 2
    assert "no built-in campaign" in capsys.readouterr().err


def test_data_build_and_validate(tmp_path: Path, real_dir: Path) -> None:
    out = tmp_path / "ds"
    assert main(["data", "build", "--out", str(out), "--minutes", "0.5",
                 "--env", "highway-day-clear"]) == 0
    assert (out / "manifest.json").is_file()
    val = tmp_path / "val"
    assert main(["data", "validate", "--real", str(real_dir), "--out", str(val),
                 "--env", "highway-day-clear,city-day-clear", "--minutes", "1"]) == 0
    assert (val / "validation.md").is_file()


def test_a_lead_trace_beyond_the_road_is_reported_on_the_console(tmp_path: Path,
                                                                 capsys) -> None:
    """A dry-road emergency stop replayed on a wet road: said once, and in results.json."""
    csv = tmp_path / "dry-stop.csv"
    rows = ["time_s,speed_mps"]
    for i in range(700):  # 25 m/s, then -7.5 m/s^2 to a standstill from t = 30 s
        t = 0.1 * i
        rows.append(f"{t:.1f},{max(0.0, 25.0 - 7.5 * max(0.0, t - 30.0)):.4f}")
    csv.write_text("\n".join(rows))
    out = tmp_path / "o"
    assert main(["simulate", "--lead-trace", str(csv), "--env",
                 "highway-day-clear,highway-day-rainy", "--no-traces", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert len(lines) == 1 and "highway-day-rainy" in lines[0] and "dry-stop.csv" in lines[0]
    assert "highway-day-clear" not in lines[0] and "PhysicsWarning" not in err
    res = json.loads((out / "results.json").read_text())
    (w,) = res["physics_warnings"]
    assert w["env"] == "highway-day-rainy" and 7.0 < w["peak_decel_mps2"] < 8.0
    assert {r["env"]: r["lead_exceeds_d_max"] for r in res["runs"]} == {
        "highway-day-clear": False, "highway-day-rainy": True}
