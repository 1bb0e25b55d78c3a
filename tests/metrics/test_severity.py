"""Severity judges danger: headway, time to collision and time below 0.55 s count, not only
the braking it took to escape."""

from __future__ import annotations

import copy

import pytest

from raccon.metrics.summary import severity


def _run(min_thw: float = 0.58, below: float = 0.0, ttc: float | None = 30.0,
         peak: float = 1.0, collision: bool = False) -> dict:
    return {"thw": {"min_s": min_thw, "below_pct": below, "above_pct": 0.0},
            "min_ttc_s": ttc, "peak_decel_mps2": peak, "collision": collision,
            "accel_rms_mps2": 0.3, "jerk_rms_mps3": 0.7}


BENIGN = _run()


@pytest.mark.parametrize(("run", "want"), [
    (_run(), "non-effective"),
    (_run(min_thw=0.57), "negligible"),
    # the ramp of the issue: 72 % of the drive below 0.55 s, minimum 0.27 s, gentle braking
    (_run(min_thw=0.27, below=72.0, peak=1.5), "severe"),
    (_run(min_thw=0.5, below=12.0), "severe"),  # 12 points more time below 0.55 s
    (_run(min_thw=0.5, below=3.0), "benign"),
    (_run(min_thw=0.4), "benign"),
    (_run(ttc=1.2), "severe"),
    (_run(ttc=2.5), "benign"),
    (_run(peak=5.5), "severe"),
    (_run(peak=4.5), "benign"),
    (_run(collision=True), "severe"),
])
def test_severity_classes(run: dict, want: str) -> None:
    assert severity(run, BENIGN) == want


def test_a_benign_run_is_judged_by_its_own_dangers_only() -> None:
    calm = _run(below=5.0)  # the environment's own events: no excess over itself
    assert severity(calm, calm) == "non-effective"
    close = _run(min_thw=0.28)
    assert severity(close, close) == "severe"


def test_a_short_ttc_the_benign_run_shares_is_not_the_attacks_doing() -> None:
    ref = _run(ttc=2.0)
    run = copy.deepcopy(ref)
    run["thw"]["min_s"] = 0.57
    assert severity(run, ref) == "negligible"
