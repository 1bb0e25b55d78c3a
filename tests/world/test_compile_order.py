"""A kernel's results do not depend on which kernel numba compiled first.

numba compiles a callee that is not inlined with the flags of its first caller and keeps
that variant (numba issue #7168); the world's engine, compiled with fast-math flags, once
made the standalone COMP law fast for every later caller, so that the training's COMP
mapping differed in its last bits between a process that had compiled the engine first and
one that had not. Two fresh processes, each with its own empty numba cache, compare.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

SCRIPT = """
import sys
import numpy as np
if sys.argv[2] == "engine-first":
    from raccon.world.environments import ENVIRONMENTS
    from raccon.world.simulation import Scenario, simulate
    from raccon.world.strategies import NaiveCacc
    simulate([Scenario(ENVIRONMENTS["highway-day-clear"])], NaiveCacc(), None, 0.05)
from raccon.world.control import acc_accel, cacc_accel
rng = np.random.default_rng(0)
x = rng.normal(size=(1000, 6)) * [1, 5, 5, 10, 1, 1] + [0, 20, 20, 15, 8, 8]
np.save(sys.argv[1], np.array([[cacc_accel(*r), acc_accel(*r)] for r in x]))
"""


def _run(out: Path, order: str, cache: Path) -> np.ndarray:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache)}
    subprocess.run([sys.executable, "-c", SCRIPT, str(out), order], check=True, env=env,
                   capture_output=True)
    return np.load(out)


def test_the_comp_laws_give_the_same_bits_whatever_was_compiled_first(tmp_path: Path) -> None:
    first = _run(tmp_path / "a.npy", "engine-first", tmp_path / "cache-a")
    alone = _run(tmp_path / "b.npy", "alone", tmp_path / "cache-b")
    assert np.isfinite(first).all()
    np.testing.assert_array_equal(first, alone)
