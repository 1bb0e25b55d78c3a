"""A seeded sample of the attack taxonomy: every valid combination of operation, frequency,
mechanism and bias kind, with drawn parameters (``builtin:taxonomy-sample``).

The hand-written ``builtin:taxonomy`` names one attack per class; a detector tuned on it
meets little else. :func:`taxonomy_sample` walks every combination the spec accepts (120:
3 operations x 3 frequencies x the mechanisms and bias kinds each operation admits) and
draws ``per_cell`` attacks in each: a start within the first minute, periods of 0.5-20 s,
windows of 0.5-10 s, bias magnitudes of up to 4 m/s^2 (or m/s on the speed field, a quarter
of the biased attacks), ramps of up to 0.2 per second, sinusoids of 0.2-6 rad/s, replay
delays of 0.5-20 s, flood rates of 500-20000 packets per second and masquerade sequence
jumps of 1-8. The same seed gives the same campaign; ``tools/make_taxonomy_sample.py`` writes
the built-in file and checks it.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from raccon.attacks.spec import AttackSpec, Campaign

OPERATIONS = ("mutation", "fabrication", "delivery_prevention")
FREQUENCIES = ("discrete", "cluster", "continuous")
MECHANISMS = ("mitm", "falsification", "masquerade", "replay", "flooding", "jamming",
              "misdirection")
BIAS_KINDS = (None, "constant", "linear", "sinusoidal", "random", "floor", "scale")


def _valid(op: str, freq: str, mech: str, kind: str | None) -> bool:
    """Whether the spec accepts this combination (probed with neutral parameters)."""
    probe: dict[str, Any] = {"name": "probe", "operation": op, "frequency": freq,
                             "start_s": 10.0, "mechanism": mech}
    if freq != "continuous":
        probe["period_s"] = 5.0
    if freq == "cluster":
        probe["duration_s"] = 2.0
    if kind is not None:
        probe["bias"] = _bias(kind, np.random.default_rng(0), "acceleration")
    try:
        AttackSpec(**probe)
    except ValueError:
        return False
    return True


def _bias(kind: str, rng: np.random.Generator, field: str) -> dict[str, float | str]:
    scale = 1.0 if field == "acceleration" else 0.75
    if kind == "constant":
        return {"kind": kind, "b": round(float(rng.uniform(-4, 4)) * scale, 3)}
    if kind == "linear":
        return {"kind": kind, "b": round(float(rng.uniform(-0.2, 0.2)) * scale, 4)}
    if kind == "sinusoidal":
        return {"kind": kind, "b": round(float(rng.uniform(0.5, 4)) * scale, 3),
                "f": round(float(rng.uniform(0.2, 6)), 3)}
    if kind == "random":
        low = float(rng.uniform(-4, 2)) * scale
        return {"kind": kind, "low": round(low, 3),
                "high": round(low + float(rng.uniform(0.5, 5)) * scale, 3)}
    if kind == "floor":
        return {"kind": kind, "b": round(float(rng.uniform(-2, 2)) * scale, 3)}
    return {"kind": kind, "b": round(float(rng.uniform(-1, 4)), 3)}  # scale: a factor


def _mechanism(mech: str, op: str, rng: np.random.Generator) -> dict[str, Any] | str:
    if mech == "replay":
        return {"kind": mech, "delay_s": round(float(rng.uniform(0.5, 20)), 2)}
    if mech == "flooding":
        rate = float(np.exp(rng.uniform(np.log(500), np.log(20000))))
        return {"kind": mech, "burst_rate_hz": round(rate)}
    if mech == "masquerade":
        return {"kind": mech, "seq_jump": int(rng.integers(1, 9))}
    return mech


def taxonomy_sample(per_cell: int = 2, seed: int = 0) -> Campaign:
    """``per_cell`` attacks for each valid (operation, frequency, mechanism, bias kind)."""
    if not 1 <= per_cell <= 100:
        raise ValueError(f"per_cell: got {per_cell!r}; expected 1 to 100")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    attacks = []
    for op, freq, mech, kind in itertools.product(OPERATIONS, FREQUENCIES, MECHANISMS,
                                                  BIAS_KINDS):
        if not _valid(op, freq, mech, kind):
            continue
        for i in range(per_cell):
            spec: dict[str, Any] = {
                "name": f"{op[:4]}-{freq[:4]}-{mech[:6]}-{kind or 'none'}-{i}",
                "operation": op, "frequency": freq,
                "start_s": round(float(rng.uniform(10, 60)), 2),
                "mechanism": _mechanism(mech, op, rng)}
            if freq != "continuous":
                period = float(rng.uniform(0.5, 20))
                spec["period_s"] = round(period, 2)
                if freq == "cluster":
                    spec["duration_s"] = round(float(rng.uniform(0.5, min(period, 10))), 2)
            if kind is not None:
                field = "speed" if rng.uniform() < 0.25 and kind != "scale" else "acceleration"
                if field == "speed":
                    spec["field"] = field
                spec["bias"] = _bias(kind, rng, field)
            attacks.append(AttackSpec(**spec))
    return Campaign(attacks=attacks, description=(
        f"taxonomy sample: {per_cell} seeded draws (seed {seed}) for each valid combination "
        "of operation, frequency, mechanism and bias kind"))
