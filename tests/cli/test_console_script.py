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
    (["simulate", "--bogus"], "No such option: --bogus"),
    (["vehicle", "drive", "--models", "m", "--env", "highway-day-clear", "--logs", "l"],
     "Missing option '--vehicle-id'"),
    (["simulate", "--out", "o", "--minutes", "abc"], "'--minutes'"),
    (["simulate", "--out", "o", "--platoon", "1"], "'--platoon'"),
    (["nosuchcommand"], "No such command 'nosuchcommand'"),
])
def test_usage_errors_are_one_line_and_exit_2(tmp_path: Path, args: list[str],
                                              expected: str) -> None:
    proc = _run(*args, cwd=tmp_path)
    assert proc.returncode == 2
    line = _one_line(proc.stderr)
    assert expected in line
    assert "--help" in line  # says where to look
    assert proc.stdout == ""


def test_input_errors_are_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = _run("simulate", "--env", "moon-day-clear", "--out", "o", cwd=tmp_path)
    assert proc.returncode == 2
    assert "moon-day-clear" in _one_line(proc.stderr)
    assert not (tmp_path / "o").exists()  # nothing written


def test_help_exits_0() -> None:
    proc = _run("simulate", "--help")
    assert proc.returncode == 0
    assert "--attacks" in proc.stdout and proc.stderr == ""
