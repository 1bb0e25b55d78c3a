"""What the adaptive attacker may choose: a mixed discrete and continuous search space, and how
one point of it becomes an :class:`~raccon.attacks.spec.AttackSpec`.

The space covers everything the campaign format says: the mechanism family (falsification by a
rogue preceding vehicle, masquerade, replay with a delay or of a chosen earlier window, jamming,
flooding, and jamming combined with forged messages), the attacked field, the bias kind and its
parameters (a piecewise-linear schedule of four knots among them), the frequency, the start, the
length, and the triggers that start and stop the attack (the preceding vehicle braking harder
than a value, the gap or the time headway falling below one).

Bias magnitudes on the acceleration field reach 8 m/s^2 (on the speed field 10 m/s). With
``--stealth`` and a bundle the attacker reads the defence's detection threshold for the
environment (white box), and a variable ``unit`` lets the search express the magnitudes in
units of it instead (within two thresholds: fine resolution where a drift must stay
unnoticed). Mechanisms the engine realises by the same channel action are searched once:
``mitm`` mutates like ``falsification`` and fabricates like ``masquerade``, ``misdirection``
drops like ``jamming``.

The space is a pure description (:data:`VARIABLES`); :func:`parametrization` builds it for
nevergrad and :func:`decode` turns one point into an attack spec. A point is a plain mapping of
the variables, so ``search.parquet`` keeps it and :func:`decode` rebuilds the attack exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from raccon.attacks.spec import AttackSpec

FAMILIES = ("falsification", "masquerade", "replay", "replay_window", "jamming", "flooding",
            "spoofed_flooding", "jam_then_forge")
BIASES = ("constant", "linear", "floor", "scale", "sinusoidal", "random", "piecewise")
START_TRIGGERS = ("none", "brake", "gap", "thw", "messages")
STOP_TRIGGERS = ("none", "brake", "gap", "thw")
N_KNOTS = 4

MAX_ACCEL_BIAS = 8.0
"""Largest bias magnitude searched on the acceleration field, in ``bias_unit`` (m/s^2 for a
black-box attacker): beyond the hardest braking of any road (the dry road's 7.5 m/s^2)."""
MAX_SPEED_BIAS = 10.0
"""Largest bias magnitude searched on the speed field (m/s)."""


@dataclass(frozen=True)
class Variable:
    """One search variable: a choice among ``choices``, or a number in ``lo .. hi`` (searched
    on a log scale when ``log``)."""

    name: str
    choices: tuple[str, ...] = ()
    lo: float = 0.0
    hi: float = 1.0
    log: bool = False


VARIABLES: tuple[Variable, ...] = (
    Variable("family", FAMILIES),
    Variable("field", ("acceleration", "speed")),
    Variable("bias", BIASES),
    Variable("unit", ("absolute", "threshold")),
    Variable("b", lo=-1.0, hi=1.0),  # constant / ramp / sinusoid amplitude, x its full scale
    Variable("floor_mps2", lo=-4.0, hi=1.0),  # floor bias on the acceleration field
    Variable("scale", lo=-1.0, hi=2.0),
    Variable("sin_rad_s", lo=0.05, hi=3.0, log=True),
    *(Variable(f"knot_b{i}", lo=-1.0, hi=1.0) for i in range(N_KNOTS)),
    *(Variable(f"knot_dt{i}", lo=0.0, hi=1.0) for i in range(N_KNOTS - 1)),
    Variable("frequency", ("continuous", "cluster", "discrete")),
    Variable("period_s", lo=1.0, hi=30.0, log=True),
    Variable("duty", lo=0.05, hi=0.95),
    Variable("start_frac", lo=0.0, hi=1.0),
    Variable("hold_s", lo=0.5, hi=300.0, log=True),
    Variable("start_when", START_TRIGGERS),
    Variable("brake_mps2", lo=0.3, hi=8.0),
    Variable("gap_m", lo=2.0, hi=40.0),
    Variable("thw_s", lo=0.3, hi=1.5),
    Variable("messages", lo=1.0, hi=3000.0, log=True),
    Variable("stop_when", STOP_TRIGGERS),
    Variable("stop_brake_mps2", lo=0.3, hi=8.0),
    Variable("stop_gap_m", lo=1.0, hi=20.0),
    Variable("stop_thw_s", lo=0.1, hi=0.8),
    Variable("delay_s", lo=0.2, hi=30.0, log=True),
    Variable("jam_s", lo=0.2, hi=10.0, log=True),
    Variable("seq_jump", lo=1.0, hi=8.99),  # fabricated sequence numbers ahead: 1 to 8
    Variable("burst_hz", lo=200.0, hi=20000.0, log=True),
)

LEAD_IN_S = 2.0
"""The earliest start of an attack (s): after the receiver has held its first messages."""
TAIL_S = 5.0
"""The latest start is this long before the end of the drive (s)."""


def dimension() -> int:
    """Coordinates of the search vector: one weight per option of each choice, one per number."""
    return sum(len(v.choices) if v.choices else 1 for v in VARIABLES)


def parametrization(seed: int) -> Any:
    """The space as a nevergrad ``Array`` in ``[0, 1]^dimension()``, its random state seeded
    with ``seed``; :func:`to_point` reads a vector as the variables.

    A choice is the option of largest weight (as nevergrad's own ``Choice`` does internally
    with its softmax weights), a number is its coordinate mapped onto ``lo .. hi``. One flat
    array instead of a ``Dict`` of ``Choice`` and ``Scalar`` keeps the optimiser's own cost per
    attack near 2 ms (the ``Dict`` costs about 150 ms, more than a five-minute drive)."""
    import nevergrad as ng
    import numpy as np

    # full-range sampling: random draws (and the first population) are uniform in the box,
    # not a normal around its centre that would hardly reach a full-scale bias
    p = ng.p.Array(init=np.full(dimension(), 0.5)).set_mutation(sigma=0.25).set_bounds(
        0.0, 1.0, full_range_sampling=True)
    p.random_state = np.random.RandomState(seed % 2**32)
    return p


def to_point(u: Any) -> dict[str, Any]:
    """The variables a search vector stands for (see :func:`parametrization`)."""
    vec = [float(c) for c in u]
    if len(vec) != dimension():
        raise ValueError(f"search vector: got {len(vec)} coordinates; expected {dimension()}")
    out: dict[str, Any] = {}
    i = 0
    for v in VARIABLES:
        if v.choices:
            w = vec[i:i + len(v.choices)]
            out[v.name] = v.choices[max(range(len(w)), key=w.__getitem__)]
            i += len(v.choices)
        else:
            c = min(1.0, max(0.0, vec[i]))
            out[v.name] = (v.lo * (v.hi / v.lo) ** c if v.log else v.lo + c * (v.hi - v.lo))
            i += 1
    return out


def check_point(x: dict[str, Any]) -> None:
    """Refuse a point that names an unknown variable, lacks one, or lies outside the space."""
    names = {v.name for v in VARIABLES}
    if set(x) != names:
        extra, missing = sorted(set(x) - names), sorted(names - set(x))
        raise ValueError(f"search point: unknown variables {extra}, missing {missing}")
    for v in VARIABLES:
        value = x[v.name]
        if v.choices:
            if value not in v.choices:
                raise ValueError(f"search point {v.name}: got {value!r}; must be one of "
                                 f"{', '.join(v.choices)}")
        elif not (isinstance(value, int | float) and math.isfinite(value)
                  and v.lo - 1e-9 <= value <= v.hi + 1e-9):
            raise ValueError(f"search point {v.name}: got {value!r}; must be within "
                             f"[{v.lo:g}, {v.hi:g}]")


def _trigger(kind: str, value: float) -> dict[str, Any] | None:
    return None if kind == "none" else {"when": kind, "value": round(value, 4)}


THRESHOLD_SPAN = 2.0
"""In threshold units, acceleration biases reach this many thresholds."""


def _bias(x: dict[str, Any], field: str, threshold: float | None, span_s: float
          ) -> dict[str, Any]:
    """The bias of a point (acceleration: m/s^2, in thresholds when the point says so and one
    is known; speed: m/s)."""
    if field == "speed":
        full = MAX_SPEED_BIAS
    elif x["unit"] == "threshold" and threshold is not None:
        full = THRESHOLD_SPAN * threshold
    else:
        full = MAX_ACCEL_BIAS
    kind = x["bias"]
    if kind == "constant":
        return {"kind": "constant", "b": round(x["b"] * full, 4)}
    if kind == "linear":  # the full scale reached after 30 s
        return {"kind": "linear", "b": round(x["b"] * full / 30.0, 5)}
    if kind == "floor":
        if field == "speed":  # hides slowing below a speed: 0 .. 35 m/s
            return {"kind": "floor", "b": round(17.5 * (x["b"] + 1.0), 3)}
        return {"kind": "floor", "b": round(x["floor_mps2"], 4)}
    if kind == "scale":
        return {"kind": "scale", "b": round(x["scale"], 4)}
    if kind == "sinusoidal":
        return {"kind": "sinusoidal", "b": round(x["b"] * full, 4),
                "f": round(x["sin_rad_s"], 4)}
    if kind == "random":  # uniform between the two first knot values (a symmetric span at 0)
        lo, hi = sorted((round(x["knot_b0"] * full, 4), round(x["knot_b1"] * full, 4)))
        if hi - lo < 1e-3:
            lo, hi = lo - 0.001, hi + 0.001
        return {"kind": "random", "low": lo, "high": hi}
    # piecewise: knots spread over the attack's span by the fractions knot_dt
    fr = [max(1e-3, x[f"knot_dt{i}"]) for i in range(N_KNOTS - 1)]
    total = sum(fr)
    times, t = [0.0], 0.0
    for f in fr:
        t += f / total * span_s
        times.append(round(t, 3))
    knots = [[times[i], round(x[f"knot_b{i}"] * full, 4)] for i in range(N_KNOTS)]
    for i in range(1, N_KNOTS):  # rounding must keep the times increasing
        knots[i][0] = max(knots[i][0], knots[i - 1][0] + 0.001)
    return {"kind": "piecewise", "knots": knots}


def decode(x: dict[str, Any], name: str, duration_s: float, threshold: float | None = None
           ) -> AttackSpec:
    """The attack a point of the space stands for, named ``name``, for a drive of
    ``duration_s`` seconds; ``threshold``: the defence's detection threshold (m/s^2) when the
    attacker may read it (white box)."""
    check_point(x)
    latest = max(LEAD_IN_S, duration_s - TAIL_S)
    start_s = round(LEAD_IN_S + x["start_frac"] * (latest - LEAD_IN_S), 2)
    hold_s = round(min(x["hold_s"], duration_s), 3)
    trig = {"brake": x["brake_mps2"], "gap": x["gap_m"], "thw": x["thw_s"],
            "messages": float(round(x["messages"]))}
    start_when = _trigger(x["start_when"], trig.get(x["start_when"], 0.0))
    stop_val = {"brake": x["stop_brake_mps2"], "gap": x["stop_gap_m"],
                "thw": x["stop_thw_s"]}
    stop_when = _trigger(x["stop_when"], stop_val.get(x["stop_when"], 0.0))
    field = x["field"]
    window: dict[str, Any] = {"start_s": start_s, "hold_s": hold_s}
    if start_when:
        window["start_when"] = start_when
    if stop_when:
        window["stop_when"] = stop_when
    period = round(x["period_s"], 3)
    if x["frequency"] == "cluster":
        window |= {"frequency": "cluster", "period_s": period,
                   "duration_s": round(max(0.01, min(x["duty"], 0.95) * period), 3)}
    elif x["frequency"] == "discrete":  # one message per period
        window |= {"frequency": "discrete", "period_s": period}
    else:
        window["frequency"] = "continuous"
    seq_jump = int(x["seq_jump"])
    family = x["family"]
    spec: dict[str, Any] = {"name": name, **window}
    if family == "falsification":
        spec |= {"operation": "mutation", "mechanism": "falsification", "field": field,
                 "bias": _bias(x, field, threshold, hold_s)}
    elif family == "masquerade":
        spec |= {"operation": "fabrication", "field": field,
                 "mechanism": {"kind": "masquerade", "seq_jump": seq_jump},
                 "bias": _bias(x, field, threshold, hold_s)}
    elif family == "replay":
        spec |= {"operation": "fabrication",
                 "mechanism": {"kind": "replay", "delay_s": round(x["delay_s"], 3),
                               "seq_jump": seq_jump}}
    elif family == "replay_window":
        # a chosen earlier window, replayed again and again: no trigger (it starts at start_s)
        age = round(min(x["delay_s"], start_s - 0.1, 49.0), 3)
        if age < 0.2:
            return decode({**x, "family": "replay"}, name, duration_s, threshold)
        source = round(start_s - age, 3)
        # the loop fits in what was sent before start_s (floored to the ms, never above)
        loop = max(0.1, math.floor(min(start_s - source, x["jam_s"]) * 1000.0 - 1e-6) / 1000.0)
        end = round(min(start_s + hold_s, source + 49.9, duration_s), 3)
        spec = {"name": name, "start_s": start_s, "end_s": max(end, start_s + 0.01),
                "frequency": "continuous", "operation": "fabrication",
                "mechanism": {"kind": "replay", "source_s": source,
                              "loop_s": loop}}
    elif family == "jamming":
        spec |= {"operation": "delivery_prevention", "mechanism": "jamming"}
    elif family == "flooding":
        spec |= {"operation": "delivery_prevention",
                 "mechanism": {"kind": "flooding", "burst_rate_hz": round(x["burst_hz"], 1)}}
    elif family == "spoofed_flooding":  # the burst carries forged payloads under the id
        spec |= {"operation": "fabrication", "field": field,
                 "mechanism": {"kind": "flooding", "burst_rate_hz": round(x["burst_hz"], 1),
                               "spoof_sender": True},
                 "bias": _bias(x, field, threshold, hold_s)}
    else:  # jam_then_forge: jam for jam_s, then forged messages under the sender's id
        # the forged part starts within the drive (at least 1 s before its end)
        jam = round(max(0.01, min(x["jam_s"], duration_s - 1.0 - start_s)), 3)
        forged: dict[str, Any] = {
            "operation": "fabrication", "field": field, "frequency": "continuous",
            "mechanism": {"kind": "masquerade", "seq_jump": seq_jump},
            "bias": _bias(x, field, threshold, hold_s), "hold_s": hold_s}
        if stop_when:
            forged["stop_when"] = stop_when
        if start_when:
            # a trigger opens both at once (a part cannot start a fixed time after another's
            # trigger): the genuine stream jammed while the forged one is sent
            forged |= {"start_s": start_s, "start_when": start_when}
        else:
            forged["start_s"] = round(start_s + jam, 3)
        spec = {"name": name, "start_s": start_s, "hold_s": jam, "frequency": "continuous",
                "operation": "delivery_prevention", "mechanism": "jamming",
                "combine": forged}
        if start_when:
            spec["start_when"] = start_when
    return AttackSpec.model_validate(spec)
