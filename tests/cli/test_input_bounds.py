"""Bad numbers, files and installations: one clear line naming the value, exit status 2.

Huge integers, unbounded durations, NaN, text that is no number, traces too short or too long,
a missing optional extra: each is reported on stderr as one line (a YAML syntax error keeps
PyYAML's account below its first line) that names the option or field and the value, with the
range where there is one, and never as a traceback or a ``MemoryError``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import raccon.training.train as train_module
from raccon.cli import main

HUGE = "9" * 400


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    for leak in ("Traceback", "OverflowError", "MemoryError", "ModuleNotFoundError"):
        assert leak not in err, err
    return err


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    lines = [ln for ln in _err(capsys).splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return lines[0]


# ------------------------------------------------------------------ huge integers


def test_a_400_digit_seq_jump_is_out_of_range(tmp_path: Path, capsys) -> None:
    camp = tmp_path / "c.yaml"
    camp.write_text("attacks:\n  - {name: m, operation: fabrication, frequency: continuous, "
                    "bias: {kind: constant, b: 1}, mechanism: {kind: masquerade, seq_jump: "
                    f"{HUGE}}}}}\n")
    assert main(["simulate", "--attacks", str(camp), "--out", str(tmp_path / "o")]) == 2
    err = _err(capsys)
    line = next(ln for ln in err.splitlines() if "mechanism.seq_jump" in ln)
    assert "attacks[0].mechanism.seq_jump: got 9999" in line
    assert "...; out of range: must be within [1, 1e6]" in line
    assert len(line.split("got ")[1].split(";")[0]) == 80  # the value, cut to 80 characters
    assert not (tmp_path / "o").exists()


def test_a_400_digit_time_in_a_float_field_is_out_of_range(tmp_path: Path, capsys) -> None:
    camp = tmp_path / "c.yaml"
    camp.write_text("attacks:\n  - {name: m, operation: mutation, frequency: continuous, "
                    f"start_s: {HUGE}, bias: {{kind: constant, b: 1}}, mechanism: mitm}}\n")
    assert main(["simulate", "--attacks", str(camp), "--out", str(tmp_path / "o")]) == 2
    assert "attacks[0].start_s: got 9999" in (err := _err(capsys))
    assert "out of range: must be within [0, 1e6] s" in err


@pytest.mark.parametrize(("option", "value", "range_"), [
    ("--platoon", HUGE, "[2, 16]"),
    ("--ego-index", HUGE, "[1, 15]"),
    ("--platoon", "9" * 5000, "[2, 16]"),  # beyond what int() converts from text
    ("--replicates", HUGE, "[1, 1000]"),
    ("--seed", HUGE, "[0, 9223372036854775808)"),
    ("--minutes", HUGE, "[0.01, 1440] min"),  # read as a float: beyond 1.8e308, not "inf"
])
def test_huge_integer_options_are_out_of_range(tmp_path: Path, capsys, option: str,
                                               value: str, range_: str) -> None:
    assert main(["simulate", option, value, "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert f"'{option}'" in line and "..." in line
    assert "got 99999" in line or "got '99999" in line  # the number, or the text typed
    assert f"out of range: must be within {range_}" in line


# ------------------------------------------------------------------ numeric options


@pytest.mark.parametrize(("args", "parts"), [
    (["--platoon", "1"], ["'--platoon'", "got 1;", "must be within [2, 16]"]),
    (["--platoon", "17"], ["'--platoon'", "got 17;", "must be within [2, 16]"]),
    (["--platoon", "two"], ["'--platoon'", "got 'two'; not an integer"]),
    (["--ego-index", "0"], ["'--ego-index'", "got 0;", "must be within [1, 15]"]),
    (["--minutes", "abc"], ["'--minutes'", "got 'abc'; not a number",
                            "[0.01, 1440] min"]),
    (["--minutes", "nan"], ["'--minutes'", "got nan; not a finite number",
                            "[0.01, 1440] min (at most 24 h)"]),
    (["--minutes", "inf"], ["'--minutes'", "got inf; not a finite number"]),
    (["--minutes", "1e9"], ["'--minutes'", "got 1000000000.0; out of range",
                            "[0.01, 1440] min (at most 24 h)"]),
    (["--minutes", "0"], ["'--minutes'", "got 0.0; out of range"]),
    (["--seed", "-1"], ["'--seed'", "got -1; out of range: must be within [0, "]),
    (["--seed", "1.5"], ["'--seed'", "got '1.5'; not an integer"]),
    (["--replicates", "0"], ["'--replicates'", "got 0;", "[1, 1000]"]),
    (["--lag-s", "slow"], ["'--lag-s'", "got 'slow'; not a number"]),
])
def test_numeric_option_errors_name_the_value_and_range(tmp_path: Path, capsys,
                                                        args: list[str], parts: list[str]
                                                        ) -> None:
    assert main(["simulate", *args, "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert line.startswith("raccon simulate: error: Invalid value for")
    for part in parts:
        assert part in line
    assert not (tmp_path / "o").exists()


def test_the_last_seed_of_the_replicates_is_bounded_too(tmp_path: Path, capsys) -> None:
    assert main(["simulate", "--seed", str(2**63 - 1), "--replicates", "2",
                 "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert "--seed: got 9223372036854775807 with --replicates 2" in line
    assert "9223372036854775808, is out of range" in line


@pytest.mark.parametrize("command", [
    ["simulate", "--out", "o"],
    ["evaluate", "--model", "m", "--out", "o"],
    ["data", "build", "--out", "o"],
    ["data", "validate", "--out", "o"],
    ["demo", "--out", "o"],
    ["vehicle", "drive", "--models", "m", "--env", "highway-day-clear", "--logs", "l",
     "--vehicle-id", "car-1"],
])
@pytest.mark.parametrize("value", ["1e9", "1441", "nan"])
def test_every_minutes_option_is_bounded_at_24_hours(tmp_path: Path, monkeypatch, capsys,
                                                     command: list[str], value: str) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([*command, "--minutes", value]) == 2
    line = _one_line(capsys)
    assert "'--minutes'" in line and f"got {float(value)!r}" in line
    assert "1440] min (at most 24 h)" in line
    assert list(tmp_path.iterdir()) == []  # nothing allocated, nothing written


@pytest.mark.parametrize(("command", "option", "value", "part"), [
    (["train", "--data", "d", "--out", "m"], "--epochs", "0", "[1, 10000]"),
    (["train", "--data", "d", "--out", "m"], "--hidden", "x", "got 'x'; not an integer"),
    (["fleet", "serve"], "--port", "70000", "got 70000; out of range: must be within "
                                            "[1, 65535]"),
    (["fleet", "serve"], "--max-batch-mb", "nan", "got nan; not a finite number"),
    (["fleet", "publish", "--model", "m", "--key", "k"], "--expiry-days", "-1",
     "got -1.0; out of range: must be within [0.001, 3650] days"),
    (["fleet", "retrain", "--data", "d", "--key", "k"], "--quarantine-pct", "101",
     "got 101.0; out of range: must be within [0, 100] %"),
])
def test_other_commands_name_the_value_too(tmp_path: Path, monkeypatch, capsys,
                                           command: list[str], option: str, value: str,
                                           part: str) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([*command, option, value]) == 2
    line = _one_line(capsys)
    assert f"'{option}'" in line and part in line


# ------------------------------------------------------------------ lead traces


def _csv(path: Path, rows: list[str], prefix: str = "") -> Path:
    path.write_text(prefix + "time_s,speed_mps\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_a_lead_trace_spanning_1e9_seconds_is_refused(tmp_path: Path, capsys) -> None:
    """Two rows, 0 and 1e9 s: resampled at 0.01 s that would be 745 GiB."""
    csv = _csv(tmp_path / "long.csv", ["0,10", "1e9,10"])
    assert main(["simulate", "--lead-trace", str(csv), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert str(csv) in line and "lasts 1e+09 s" in line and "at most 86400 s (24 h)" in line


def test_a_lead_trace_with_too_many_samples_is_refused(tmp_path: Path, capsys) -> None:
    csv = _csv(tmp_path / "fine.csv", ["0,10", "86000,10"])  # < 24 h, but at dt 0.001 s ...
    from raccon.world.traces import MAX_TRACE_SAMPLES, load_csv_trace

    with pytest.raises(ValueError, match=rf"would be 86000001 samples; at most "
                                         rf"{MAX_TRACE_SAMPLES}"):
        load_csv_trace(csv, dt_s=0.001)


@pytest.mark.parametrize("command", [["simulate"], ["evaluate", "--model", "m"]])
def test_a_lead_trace_too_short_says_so(tmp_path: Path, capsys, command: list[str]) -> None:
    csv = _csv(tmp_path / "short.csv", [f"{0.1 * i:.1f},10" for i in range(10)])  # 0.9 s
    if command[0] == "evaluate":  # the trace is checked before the bundle is needed
        command = ["evaluate", "--model", str(tmp_path / "no-model")]
    assert main([*command, "--lead-trace", str(csv), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert "short.csv: too short, it lasts 0.91 s; it must last at least 1.6 s" in line
    assert "duration_s" not in line and "-0.09" not in line


def test_a_utf8_csv_with_a_byte_order_mark_loads(tmp_path: Path) -> None:
    csv = _csv(tmp_path / "bom.csv", [f"{0.1 * i:.1f},20" for i in range(700)],
               prefix="\ufeff")
    out = tmp_path / "o"
    assert main(["simulate", "--lead-trace", str(csv), "--no-traces", "--out", str(out)]) == 0
    assert json.loads((out / "results.json").read_text())["runs"][0]["simulated_s"] > 60


def test_a_csv_that_is_not_utf8_names_the_file(tmp_path: Path, capsys) -> None:
    csv = tmp_path / "latin1.csv"
    csv.write_bytes("time_s,speed_mps\n0,1\n1,2\n# vitesse \xe9\n".encode("latin-1"))
    assert main(["simulate", "--lead-trace", str(csv), "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert str(csv) in line and "not UTF-8 text" in line


def test_a_corrupt_ngsim_file_is_named(tmp_path: Path, capsys) -> None:
    real = tmp_path / "real"
    (real / "ngsim-i80").mkdir(parents=True)
    bad = real / "ngsim-i80" / "ngsim_i80_platoons.npz"
    bad.write_bytes(b"\x80\x04 not a zip archive at all")
    assert main(["simulate", "--lead-trace", "ngsim:1", "--real", str(real),
                 "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert f"{bad}: not a readable NGSIM .npz file" in line
    truncated = bad.with_name("ngsim_i80_platoons.npz")
    import numpy as np

    np.savez(truncated, lane1_v=np.zeros((5, 100)))
    truncated.write_bytes(truncated.read_bytes()[:150])
    assert main(["simulate", "--lead-trace", "ngsim:1", "--real", str(real),
                 "--out", str(tmp_path / "o")]) == 2
    assert f"{bad}: not a readable NGSIM .npz file" in _one_line(capsys)


# ------------------------------------------------------------------ other inputs


def test_a_yaml_syntax_error_starts_with_file_line_and_column(tmp_path: Path, capsys) -> None:
    camp = tmp_path / "c.yaml"
    camp.write_text("attacks:\n  - name: a: b\n")
    assert main(["simulate", "--attacks", str(camp), "--out", str(tmp_path / "o")]) == 2
    first, *rest = [ln for ln in _err(capsys).splitlines() if ln.strip()]
    assert first == (f"error: campaign file {camp} is not valid YAML: line 2, column 12: "
                     "mapping values are not allowed here")
    assert any(f'in "{camp}", line 2, column 12' in ln for ln in rest)  # PyYAML's account


@pytest.mark.parametrize(("args", "part"), [
    (["simulate", "--env", "highway-day-clear,,"], "(item 2 of 3); an empty name"),
    (["simulate", "--env", ",highway-day-clear"], "(item 1 of 2); an empty name"),
    (["reproduce", "--only", ""], "--only: got ''; an empty experiment name"),
    (["reproduce", "--only", "impact,,validation"], "(item 2 of 3); an empty experiment"),
    (["reproduce", "--env", ""], "no environment given"),
])
def test_empty_list_items_are_refused(tmp_path: Path, capsys, args: list[str],
                                      part: str) -> None:
    assert main([*args, "--out", str(tmp_path / "o")]) == 2
    line = _one_line(capsys)
    assert part in line
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------ missing extras


@pytest.mark.parametrize(("blocked", "args", "extra"), [
    ("torch", ["train", "--data", "{data}", "--out", "m"], "train"),
    ("torch", ["reproduce", "--quick", "--out", "r"], "train"),
    ("sklearn", ["reproduce", "--quick", "--out", "r"], "train"),
    ("torch", ["fleet", "retrain", "--data", "d", "--key", "k"], "train"),
    ("sqlalchemy", ["fleet", "status"], "fleet"),
    ("fastapi", ["fleet", "serve", "--port", "1"], "fleet"),
    ("cryptography", ["fleet", "keygen", "--out", "keys"], "fleet"),
    ("httpx", ["vehicle", "upload", "--server", "http://127.0.0.1:9", "--token", "t",
               "--logs", "l"], "vehicle"),
    ("cryptography", ["vehicle", "sync", "--server", "http://127.0.0.1:9", "--trust-key",
                      "k.pub", "--models", "m"], "vehicle"),
    ("tuf", ["vehicle", "sync", "--server", "http://127.0.0.1:9", "--trust-root",
             "root.json", "--models", "m"], "vehicle"),
    ("tuf", ["fleet", "trust-init", "--root-key", "r.key", "--targets-key", "t.pub"],
     "fleet"),
])
def test_a_missing_extra_is_one_line_naming_it(tmp_path: Path, monkeypatch, capsys,
                                               blocked: str, args: list[str], extra: str
                                               ) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "manifest.json").write_text("{}")
    monkeypatch.setitem(sys.modules, blocked, None)  # import raises ModuleNotFoundError
    with pytest.raises(ModuleNotFoundError):
        __import__(blocked)
    argv = [a.replace("{data}", str(tmp_path / "ds")) for a in args]
    assert main(argv) == 2
    assert _one_line(capsys) == (f"error: this command needs the '{extra}' extra: "
                                 f'pip install -e ".[{extra}]"')
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # failed before any work


def test_a_missing_extra_met_on_import_is_one_line(tmp_path: Path, monkeypatch,
                                                   capsys) -> None:
    """Where no check ran first, the ModuleNotFoundError itself is turned into the line."""

    def missing(*args: object, **kwargs: object) -> None:
        import sklearn.svm  # noqa: F401  (blocked below)

    monkeypatch.setattr(train_module, "train_bundle", missing)
    monkeypatch.setitem(sys.modules, "sklearn", None)
    monkeypatch.setitem(sys.modules, "sklearn.svm", None)
    (tmp_path / "ds").mkdir()
    assert main(["train", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "m")]) == 2
    err = _err(capsys)
    assert err.strip().splitlines()[-1] == ("error: this command needs the 'train' extra: "
                                            'pip install -e ".[train]"')


def test_a_broken_extra_is_one_line_too(tmp_path: Path, monkeypatch, capsys) -> None:
    """Present but failing to import (ImportError, not ModuleNotFoundError): say so."""

    def broken(*args: object, **kwargs: object) -> None:
        raise ImportError("libtorch_cpu.so: cannot open shared object file", name="torch")

    monkeypatch.setattr(train_module, "train_bundle", broken)
    (tmp_path / "ds").mkdir()
    assert main(["train", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]
    assert line.startswith("error: this command needs the 'train' extra, but importing torch "
                           "failed (libtorch_cpu.so: cannot open shared object file); "
                           'reinstall it: pip install -e ".[train]"')
    assert "Traceback" not in err


def test_an_unknown_missing_module_is_not_disguised(tmp_path: Path, monkeypatch) -> None:
    """Only the extras' modules are mapped; any other missing module is a bug and says so."""

    def broken(*args: object, **kwargs: object) -> None:
        raise ModuleNotFoundError("No module named 'raccon_nonexistent'",
                                  name="raccon_nonexistent")

    monkeypatch.setattr(train_module, "train_bundle", broken)
    with pytest.raises(ModuleNotFoundError, match="raccon_nonexistent"):
        main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "m")])


def test_vehicle_drive_needs_no_fleet_extra(tmp_path: Path) -> None:
    """``pip install raccon[vehicle]``: no SQLAlchemy, yet ``vehicle drive`` runs (its id
    check lives in raccon.ids). In a fresh interpreter, so no module this test blocks leaks
    into the others."""
    code = (
        "import sys\n"
        "sys.modules['sqlalchemy'] = None  # import raises ModuleNotFoundError\n"
        "from raccon.cli import main\n"
        f"args = ['vehicle', 'drive', '--models', {str(tmp_path / 'none')!r}, '--env',\n"
        f"        'highway-day-clear', '--logs', {str(tmp_path / 'logs')!r}]\n"
        "assert main([*args, '--vehicle-id', 'car 1']) == 2\n"
        "assert main([*args, '--vehicle-id', 'car-1']) == 2\n"
        "assert 'raccon.fleet.db' not in sys.modules\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 2 and "Traceback" not in proc.stderr
    assert "invalid vehicle id 'car 1'" in lines[0]
    assert "no model is installed in" in lines[1]  # got past every import


def test_demo_without_torch_skips_raccon(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "torch", None)
    assert main(["demo", "--out", str(tmp_path / "d"), "--minutes", "0.1"]) == 0
    out = capsys.readouterr().out
    assert 'torch is not installed (pip install -e ".[train]"): skipping RACCON' in out
    assert not (tmp_path / "d" / "model").exists()


@pytest.mark.parametrize(("blocked", "args"), [
    ("fastapi", ["fleet", "serve", "--help"]),
    ("torch", ["train", "--help"]),
    ("httpx", ["vehicle", "sync", "--help"]),
])
def test_help_needs_no_extra(monkeypatch, capsys, blocked: str, args: list[str]) -> None:
    monkeypatch.setitem(sys.modules, blocked, None)
    assert main(args) == 0
    assert "Usage: raccon" in capsys.readouterr().out
