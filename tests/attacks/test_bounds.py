"""Bounds of attack specs and mechanism parameters, and errors that name field and value.

A spec that the engine would silently turn into something else (a random bias whose range
overflows, so every forged value is non-finite and the attack becomes jamming; a period so
short that the window test overflows) is refused with a message stating the valid range.
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from raccon.attacks.mechanisms import MECHANISMS, ReplayParams, compile_attack
from raccon.attacks.spec import (
    MAX_BIAS,
    MAX_BIAS_FREQ_RAD_S,
    MAX_TIME_S,
    MIN_PERIOD_S,
    AttackSpec,
    Bias,
    CampaignError,
    builtin_campaign,
    parse_campaign,
)
from raccon.validation_errors import (
    MAX_REPR,
    NamedValidationError,
    Range,
    format_validation_error,
    short_repr,
)
from raccon.world import attack_kernels
from raccon.world import layout as lay


def _err(attack: dict[str, Any]) -> str:
    with pytest.raises(CampaignError) as exc:
        parse_campaign({"attacks": [attack]}, "bounds-test")
    return str(exc.value)


# --------------------------------------------------------------------------- the issue's cases


def test_overflowing_random_bias_is_refused(attack: dict[str, dict[str, Any]]) -> None:
    # high - low overflows to inf: every forged value would be non-finite (silent jamming)
    msg = _err({**attack["mutation"], "bias": {"kind": "random", "low": -1e308, "high": 1e308}})
    assert "attacks[0].bias.low: got -1e+308; out of range: must be within [-1000, 1000]" in msg
    assert "attacks[0].bias.high: got 1e+308; out of range: must be within [-1000, 1000]" in msg


def test_subnormal_discrete_period_is_refused(attack: dict[str, dict[str, Any]]) -> None:
    msg = _err({**attack["jamming"], "period_s": 5e-324})
    assert "attacks[0].period_s: got 5e-324; out of range: must be within [0.01, 1e6] s" in msg


@pytest.mark.parametrize("param", ["delay_s", "rate_hz", "phase_s"])
def test_nan_mechanism_parameter_is_not_finite_not_out_of_range(
        attack: dict[str, dict[str, Any]], param: str) -> None:
    msg = _err({**attack["replay"], "mechanism": {"kind": "replay", param: math.nan}})
    assert f"attacks[0].mechanism.{param}: got nan; not a finite number: must be within" in msg
    assert "<=" not in msg and "less than" not in msg


def test_the_issue_example_names_the_value(attack: dict[str, dict[str, Any]]) -> None:
    msg = _err({**attack["mutation"], "operation": "teleport"})
    assert msg.splitlines()[1].strip() == (
        "attacks[0].operation: got 'teleport'; expected one of 'mutation', 'fabrication', "
        "'delivery_prevention'")


# --------------------------------------------------------------------------- every bound


OUT_OF_RANGE: list[tuple[str, str, dict[str, Any], str]] = [
    # (label, base attack, changes, expected line)
    ("bias b above", "mutation", {"bias": {"kind": "constant", "b": 1000.5}},
     "attacks[0].bias.b: got 1000.5; out of range: must be within [-1000, 1000]"),
    ("bias b below", "mutation", {"bias": {"kind": "floor", "b": -2e3}},
     "attacks[0].bias.b: got -2000.0; out of range: must be within [-1000, 1000]"),
    ("linear ramp rate", "mutation", {"bias": {"kind": "linear", "b": 1e6}},
     "attacks[0].bias.b: got 1000000.0; out of range: must be within [-1000, 1000]"),
    ("scale factor", "mutation", {"bias": {"kind": "scale", "b": 1e300}},
     "attacks[0].bias.b: got 1e+300; out of range: must be within [-1000, 1000]"),
    ("sinusoid frequency", "mutation", {"bias": {"kind": "sinusoidal", "b": 1, "f": 5e3}},
     "attacks[0].bias.f: got 5000.0; out of range: must be within [-1000, 1000] rad/s"),
    ("NaN sinusoid frequency", "mutation",
     {"bias": {"kind": "sinusoidal", "b": 1, "f": math.nan}},
     "attacks[0].bias.f: got nan; not a finite number: must be within [-1000, 1000] rad/s"),
    ("boolean bias", "mutation", {"bias": {"kind": "constant", "b": True}},
     "attacks[0].bias.b: got True; expected a number, not a boolean"),
    ("start_s too late", "mutation", {"start_s": 2e6},
     "attacks[0].start_s: got 2000000.0; out of range: must be within [0, 1e6] s"),
    ("end_s too late", "mutation", {"end_s": 1e7},
     "attacks[0].end_s: got 10000000.0; out of range: must be within (0, 1e6] s"),
    ("end_s zero", "mutation", {"start_s": 0, "end_s": 0},
     "attacks[0].end_s: got 0; out of range: must be within (0, 1e6] s"),
    ("period_s too long", "replay", {"period_s": 1e7},
     "attacks[0].period_s: got 10000000.0; out of range: must be within [0.01, 1e6] s"),
    ("duration_s below a control step", "replay", {"duration_s": 0.001},
     "attacks[0].duration_s: got 0.001; out of range: must be within [0.01, 1e6] s"),
    ("discrete duration_s below a control step", "jamming", {"duration_s": 1e-9},
     "attacks[0].duration_s: got 1e-09; out of range: must be within [0.01, 1e6] s"),
    ("replay delay below a V2V period", "replay", {"mechanism": {"kind": "replay",
                                                                 "delay_s": 0.05}},
     "attacks[0].mechanism.delay_s: got 0.05; out of range: must be within [0.1, 50] s"),
    ("replay delay beyond the buffer", "replay", {"mechanism": {"kind": "replay",
                                                                "delay_s": 60}},
     "attacks[0].mechanism.delay_s: got 60; out of range: must be within [0.1, 50] s"),
    ("injection rate too low", "replay", {"mechanism": {"kind": "replay", "rate_hz": 1e-300}},
     "attacks[0].mechanism.rate_hz: got 1e-300; out of range: must be within [0.01, 100] Hz"),
    ("masquerade rate too high", "mutation", {"mechanism": {"kind": "masquerade",
                                                            "rate_hz": 1e3}},
     "attacks[0].mechanism.rate_hz: got 1000.0; out of range: must be within [0.01, 100] Hz"),
    ("phase beyond 10 s", "mutation", {"mechanism": {"kind": "mitm", "phase_s": 11}},
     "attacks[0].mechanism.phase_s: got 11; out of range: must be within [0, 10] s"),
    ("seq_jump zero", "mutation", {"mechanism": {"kind": "masquerade", "seq_jump": 0}},
     "attacks[0].mechanism.seq_jump: got 0; out of range: must be within [1, 1e6]"),
    ("seq_jump huge", "mutation", {"mechanism": {"kind": "mitm", "seq_jump": 10**7}},
     "attacks[0].mechanism.seq_jump: got 10000000; out of range: must be within [1, 1e6]"),
    ("burst rate below 1 Hz", "replay",
     {"mechanism": {"kind": "flooding", "burst_rate_hz": 0.5},
      "bias": {"kind": "constant", "b": 1}},
     "attacks[0].mechanism.burst_rate_hz: got 0.5; out of range: must be within [1, 1e6] Hz"),
    ("NaN seq_jump", "mutation", {"mechanism": {"kind": "mitm", "seq_jump": math.nan}},
     "attacks[0].mechanism.seq_jump: got nan; expected a finite number"),
]


@pytest.mark.parametrize(("base", "changes", "line"),
                         [(b, c, line) for _, b, c, line in OUT_OF_RANGE],
                         ids=[case[0] for case in OUT_OF_RANGE])
def test_out_of_range_names_field_value_and_range(attack: dict[str, dict[str, Any]],
                                                  base: str, changes: dict[str, Any],
                                                  line: str) -> None:
    msg = _err({**attack[base], **changes})
    assert msg.splitlines()[0] == "invalid campaign bounds-test:"
    assert f"  {line}" in msg.splitlines(), msg


@pytest.mark.parametrize("changes", [
    {"bias": {"kind": "constant", "b": MAX_BIAS}},
    {"bias": {"kind": "linear", "b": -MAX_BIAS}},
    {"bias": {"kind": "sinusoidal", "b": MAX_BIAS, "f": -MAX_BIAS_FREQ_RAD_S}},
    {"bias": {"kind": "random", "low": -MAX_BIAS, "high": MAX_BIAS}},
    {"start_s": 0.0, "end_s": MAX_TIME_S},
    {"start_s": MAX_TIME_S},
])
def test_values_at_the_bounds_are_accepted(attack: dict[str, dict[str, Any]],
                                           changes: dict[str, Any]) -> None:
    a = parse_campaign({"attacks": [{**attack["mutation"], **changes}]}).attacks[0]
    for key, value in changes.items():
        got = getattr(a, key)
        assert (got.model_dump(exclude_none=True) if isinstance(got, Bias) else got) == value


def test_shortest_periods_are_accepted(attack: dict[str, dict[str, Any]]) -> None:
    d = parse_campaign({"attacks": [{**attack["jamming"], "period_s": MIN_PERIOD_S}]})
    assert d.attacks[0].period_s == MIN_PERIOD_S
    c = parse_campaign({"attacks": [{**attack["replay"], "period_s": 2 * MIN_PERIOD_S,
                                     "duration_s": MIN_PERIOD_S,
                                     "mechanism": {"kind": "replay", "delay_s": 0.1,
                                                   "rate_hz": 0.01}}]})
    assert c.attacks[0].duration_s == MIN_PERIOD_S
    assert isinstance(c.attacks[0].mechanism, ReplayParams)
    assert c.attacks[0].mechanism.rate_hz == 0.01


def test_field_descriptions_state_the_ranges() -> None:
    fields = AttackSpec.model_fields
    assert "[0.01, 1e6] s" in str(fields["period_s"].description)
    assert "[0, 1e6] s" in str(fields["start_s"].description)
    assert "[-1000, 1000]" in str(Bias.model_fields["b"].description)
    assert "[0.1, 50] s" in str(ReplayParams.model_fields["delay_s"].description)
    schema = AttackSpec.model_json_schema()
    period = schema["properties"]["period_s"]["anyOf"][0]
    assert (period["minimum"], period["maximum"]) == (MIN_PERIOD_S, MAX_TIME_S)


# --------------------------------------------------------------------------- finite forgeries


@st.composite
def _extreme_attacks(draw: st.DrawFn) -> AttackSpec:
    """Valid specs drawn towards their bounds."""
    edge = st.sampled_from([-MAX_BIAS, MAX_BIAS, -1e-300, 0.0]) | st.floats(-MAX_BIAS, MAX_BIAS)
    kind = draw(st.sampled_from(["constant", "linear", "sinusoidal", "random", "floor",
                                 "scale", "piecewise"]))
    if kind == "piecewise":
        times = sorted(set(draw(st.lists(st.sampled_from([0.0, MAX_TIME_S])
                                         | st.floats(0.0, MAX_TIME_S), min_size=2,
                                         max_size=lay.MAX_KNOTS))))
        if len(times) < 2:
            times = [0.0, MAX_TIME_S]
        bias = {"kind": kind, "knots": [[t, draw(edge)] for t in times]}
    elif kind == "random":
        lo = draw(st.sampled_from([-MAX_BIAS]) | st.floats(-MAX_BIAS, MAX_BIAS - 1))
        bias = {"kind": kind, "low": lo, "high": draw(st.floats(lo + 1e-3, MAX_BIAS))}
    elif kind == "sinusoidal":
        bias = {"kind": kind, "b": draw(edge), "f": draw(
            st.sampled_from([MAX_BIAS_FREQ_RAD_S, -MAX_BIAS_FREQ_RAD_S])
            | st.floats(-MAX_BIAS_FREQ_RAD_S, MAX_BIAS_FREQ_RAD_S))}
    else:
        bias = {"kind": kind, "b": draw(edge)}
    frequency = draw(st.sampled_from(["continuous", "cluster", "discrete"]))
    timing: dict[str, Any] = {}
    if frequency != "continuous":
        period = draw(st.sampled_from([2 * MIN_PERIOD_S, MAX_TIME_S])
                      | st.floats(2 * MIN_PERIOD_S, MAX_TIME_S))
        timing = {"period_s": period}
        if frequency == "cluster":
            timing["duration_s"] = draw(st.floats(MIN_PERIOD_S, 0.99 * period))
    return AttackSpec.model_validate({
        "name": "x", "operation": "mutation", "frequency": frequency, "bias": bias,
        "mechanism": draw(st.sampled_from(["mitm", "falsification", "masquerade"])),
        "field": draw(st.sampled_from(["acceleration", "speed"])),
        "start_s": draw(st.sampled_from([0.0, MAX_TIME_S - 1]) | st.floats(0, MAX_TIME_S - 1)),
        **timing})


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_extreme_attacks(), st.floats(0.0, MAX_TIME_S), st.sampled_from([-40.0, 0.0, 35.0]))
def test_every_valid_spec_forges_finite_values(spec: AttackSpec, t: float, x: float) -> None:
    """Whatever a valid spec says, the forged value and the window test stay finite."""
    A = compile_attack(spec)[None, :]
    assert np.isfinite(A[0, [lay.A_START, lay.A_B, lay.A_F, lay.A_LOW, lay.A_HIGH,
                             lay.A_DURATION, lay.A_RATE, lay.A_PHASE]]).all()
    t = t + spec.start_s  # the bias clock counts from start_s, up to MAX_TIME_S later
    forged = attack_kernels.forge(A, 0, 0, t, np.uint64(12345), 7, x)
    assert math.isfinite(forged)
    attack_kernels.window_open(A[0, lay.A_ACTION], A[0, lay.A_FREQ], A[0, lay.A_START],
                        A[0, lay.A_END], A[0, lay.A_PERIOD], A[0, lay.A_DURATION], t, 0.1)
    if spec.period_s is not None:
        assert math.isfinite((t - spec.start_s) / spec.period_s)


# --------------------------------------------------------------------------- built-in suites


def _suite_names() -> list[str]:
    files = resources.files("raccon") / "suites"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".yaml"))


def test_there_are_builtin_suites() -> None:
    assert {"taxonomy", "demo", "paper-collision"} <= set(_suite_names())


@pytest.mark.parametrize("name", _suite_names())
def test_every_builtin_suite_loads_and_compiles_finite(name: str) -> None:
    c = builtin_campaign(name)
    assert c.attacks
    for a in c.attacks:
        row = compile_attack(a)
        # inf: open-ended, continuous, no hold; a triggered stage's start until it fires
        skip = [o + f for o in range(0, lay.N_A, lay.N_STAGE)
                for f in (lay.A_END, lay.A_PERIOD, lay.A_HOLD)
                + ((lay.A_START,) if row[o + lay.A_TRIG] else ())]
        finite = np.delete(row, skip)
        assert np.isfinite(finite).all(), a.name


# --------------------------------------------------------------------------- the formatter


def test_long_values_are_truncated(attack: dict[str, dict[str, Any]]) -> None:
    msg = _err({**attack["mutation"], "operation": "x" * 500})
    line = next(x for x in msg.splitlines() if "operation" in x)
    got = line.split("got ", 1)[1].split("; expected", 1)[0]
    assert got.startswith("'xxxx") and got.endswith("...")
    assert len(got) == MAX_REPR
    assert short_repr("abc") == "'abc'"
    assert short_repr(list(range(1000)), 20) == "[0, 1, 2, 3, 4, 5..."


def test_direct_construction_raises_readable_validation_error() -> None:
    with pytest.raises(NamedValidationError) as exc:
        AttackSpec(name="a", operation="mutation", frequency="discrete", period_s=5e-324,
                   bias={"kind": "constant", "b": 1}, mechanism="mitm")
    err = exc.value
    assert isinstance(err, ValidationError) and isinstance(err, ValueError)
    assert str(err) == ("invalid attack spec:\n"
                        "  period_s: got 5e-324; out of range: must be within [0.01, 1e6] s")
    assert err.errors()[0]["loc"] == ("period_s",)
    assert err.errors()[0]["input"] == 5e-324


def test_mechanism_parameters_direct_construction() -> None:
    with pytest.raises(ValueError, match=r"delay_s: got nan; not a finite number: must be "
                                         r"within \[0\.1, 50\] s"):
        ReplayParams(kind="replay", delay_s=math.nan)
    with pytest.raises(ValueError, match=r"kind: got 'mitm'; expected one of 'replay'"):
        ReplayParams(kind="mitm")


def test_user_parameters_refuse_nan_with_a_finite_message() -> None:
    """A user's MechanismParams with a plain pydantic bound also says 'finite', not '<='."""
    from pydantic import Field

    from raccon.attacks.mechanisms import MechanismParams

    class MyParams(MechanismParams):
        kind: str = "mine"
        power: float = Field(1.0, le=10)

    with pytest.raises(ValueError, match=r"power: got nan; expected a finite number"):
        MyParams(power=math.nan)
    assert "mine" not in MECHANISMS


def test_range_metadata() -> None:
    r = Range(0, 100, "Hz", lo_open=True)
    assert r.text == "(0, 100] Hz"
    assert 0 not in r and 100 in r and math.nan not in r and 1e-300 in r
    assert Range(0.01, 1e6, "s").text == "[0.01, 1e6] s"
    assert Range(-1e-3, 2.5e-7).text == "[-0.001, 2.5e-7]"


def test_format_validation_error_header_and_lines() -> None:
    try:
        Bias.model_validate({"kind": "sinusoidal", "b": 1.0})
    except ValidationError as err:
        assert format_validation_error(err, "bad") == (
            "bad:\n  f: not given; bias kind 'sinusoidal' needs the parameter 'f'")
        assert format_validation_error(err).startswith("invalid Bias:\n")
    else:  # pragma: no cover
        pytest.fail("accepted a sinusoid without f")
