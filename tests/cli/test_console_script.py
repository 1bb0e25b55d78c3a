"""The installed ``raccon`` console script, run as a user runs it (a subprocess).

Usage errors are one line on stderr and exit status 2, with no traceback or panel; so are
errors in the user's own input.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def _script() -> str:
    beside = Path(sys.executable).parent / "raccon"
    found = str(beside) if beside.is_file() else shutil.which("raccon")
    if found is None:
        pytest.fail("the raccon console script is not installed (pip install -e .)")
    return found


def _run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "80", "TERM": "xterm-256color"}
    return subprocess.run([_script(), *args], capture_output=True, text=True, timeout=120,
                          cwd=cwd, env=env, stdin=subprocess.DEVNULL)


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert "Traceback" not in err and "╭" not in err
    return lines[0]


@pytest.mark.parametrize(("args", "expected"), [
    (["simulate", "--bogus"], ["No such option: --bogus"]),
    (["vehicle", "drive", "--models", "m", "--env", "highway-day-clear", "--logs", "l"],
     ["Missing option '--vehicle-id'"]),
    (["simulate", "--out", "o", "--minutes", "abc"],
     ["'--minutes'", "got 'abc'; not a number", "[0.01, 1440] min"]),
    (["simulate", "--out", "o", "--minutes", "nan"],
     ["'--minutes'", "got nan; not a finite number: must be within [0.01, 1440] min"]),
    (["simulate", "--out", "o", "--platoon", "1"],
     ["'--platoon'", "got 1;", "out of range: must be within [2, 16]"]),
    (["simulate", "--out", "o", "--platoon", "9" * 400],
     ["'--platoon'", "got " + "9" * 77 + "...;", "must be within [2, 16]"]),
    (["simulate", "--out", "o", "--platoon", "3", "--drive", "every"],
     ["'--drive'", "got 'every'; expected one of 'ego', 'all'"]),
    (["simulate", "--out", "o", "--seed", "-1"],
     ["'--seed'", "got -1;", "must be within [0, 9223372036854775808)"]),
    (["nosuchcommand"], ["No such command 'nosuchcommand'"]),
])
def test_usage_errors_are_one_line_and_exit_2(tmp_path: Path, args: list[str],
                                              expected: list[str]) -> None:
    proc = _run(*args, cwd=tmp_path)
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    for part in expected:  # the option, the value and the range
        assert part in line
    assert "--help" in line  # says where to look
    assert proc.stdout == ""
    assert not (tmp_path / "o").exists()


def test_an_unbounded_drive_is_refused_not_allocated(tmp_path: Path) -> None:
    """``--minutes 1e9`` once tried to allocate 262 TiB; a 1e9 s lead trace 745 GiB."""
    proc = _run("simulate", "--out", "o", "--minutes", "1e9", cwd=tmp_path)
    assert proc.returncode == 2
    assert "must be within [0.01, 1440] min (at most 24 h)" in _one_line(proc.stderr)
    (tmp_path / "long.csv").write_text("time_s,speed_mps\n0,10\n1e9,10\n")
    proc = _run("simulate", "--out", "o", "--lead-trace", "long.csv", cwd=tmp_path)
    assert proc.returncode == 2
    assert "at most 86400 s (24 h) is supported" in _one_line(proc.stderr)


def test_input_errors_are_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = _run("simulate", "--env", "moon-day-clear", "--out", "o", cwd=tmp_path)
    assert proc.returncode == 2
    assert "moon-day-clear" in _one_line(proc.stderr)
    assert not (tmp_path / "o").exists()  # nothing written


def test_help_exits_0() -> None:
    proc = _run("simulate", "--help")
    assert proc.returncode == 0
    assert "--attacks" in proc.stdout and proc.stderr == ""
