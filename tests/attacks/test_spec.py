"""Attack specs and campaign files: loading, validation messages, impact, round trips."""

from __future__ import annotations

import json
import math
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from raccon.attacks.mechanisms import MECHANISMS, ReplayParams
from raccon.attacks.spec import (
    AttackSpec,
    Bias,
    Campaign,
    CampaignError,
    builtin_campaign,
    load_campaign,
    parse_campaign,
)

# --------------------------------------------------------------------------- loading

YAML_CAMPAIGN = """\
description: two attacks
attacks:
  - name: falsify
    operation: mutation
    frequency: continuous
    bias: {kind: constant, b: 1.5}
    start_s: 30
    mechanism: falsification
  - name: replay-it
    operation: fabrication
    frequency: cluster
    start_s: 10
    period_s: 20
    duration_s: 5
    mechanism: {kind: replay, delay_s: 4.0, seq_jump: 2}
"""


def _check_two_attacks(c: Campaign) -> None:
    assert isinstance(c, Campaign)
    assert [a.name for a in c.attacks] == ["falsify", "replay-it"]
    f, r = c.attacks
    assert f.operation == "mutation" and f.frequency == "continuous"
    assert f.bias == Bias(kind="constant", b=1.5)
    assert f.start_s == 30.0 and f.end_s is None
    assert f.mechanism.kind == "falsification"
    assert f.field == "acceleration"
    assert r.bias is None
    assert (r.period_s, r.duration_s) == (20.0, 5.0)
    assert isinstance(r.mechanism, ReplayParams)
    assert r.mechanism.delay_s == 4.0 and r.mechanism.seq_jump == 2
    assert r.mechanism.rate_hz == 10.0  # default kept


@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".YAML"])
def test_yaml_campaign_loads(tmp_path: Path, suffix: str) -> None:
    p = tmp_path / f"campaign{suffix}"
    p.write_text(YAML_CAMPAIGN)
    c = load_campaign(p)
    _check_two_attacks(c)
    assert c.description == "two attacks"
    assert load_campaign(str(p)) == c  # str paths too


def test_json_campaign_loads_and_equals_yaml(tmp_path: Path) -> None:
    data = yaml.safe_load(YAML_CAMPAIGN)
    pj = tmp_path / "c.json"
    pj.write_text(json.dumps(data))
    py = tmp_path / "c.yaml"
    py.write_text(YAML_CAMPAIGN)
    cj = load_campaign(pj)
    _check_two_attacks(cj)
    assert cj == load_campaign(py)


def test_campaign_file_round_trip(tmp_path: Path) -> None:
    c = builtin_campaign("taxonomy")
    p = tmp_path / "tax.yaml"
    p.write_text(yaml.safe_dump(c.model_dump(mode="json")))
    assert load_campaign(p) == c
    pj = tmp_path / "tax.json"
    pj.write_text(c.model_dump_json())
    assert load_campaign(pj) == c


def test_mechanism_as_name_or_mapping_is_the_same(attack: dict[str, dict[str, Any]]) -> None:
    a = AttackSpec.model_validate(attack["mutation"])
    b = AttackSpec.model_validate({**attack["mutation"], "mechanism": {"kind": "mitm"}})
    assert a == b
    assert a.mechanism.kind == "mitm"


def test_specs_are_frozen(attack: dict[str, dict[str, Any]]) -> None:
    a = AttackSpec.model_validate(attack["mutation"])
    with pytest.raises(Exception):  # noqa: B017 - pydantic's frozen-instance error
        a.start_s = 3.0  # type: ignore[misc]
    assert a.start_s == 10.0


# --------------------------------------------------------------------------- bad inputs


def _campaign(*attacks: dict[str, Any], **top: Any) -> dict[str, Any]:
    return {"attacks": list(attacks), **top}


def _err(data: Any) -> str:
    with pytest.raises(CampaignError) as exc:
        parse_campaign(data, "test-source")
    msg = str(exc.value)
    assert "test-source" in msg
    return msg


Mut = Callable[[dict[str, dict[str, Any]]], dict[str, Any]]

BAD_CASES: list[tuple[str, Mut, list[str]]] = [
    ("unknown top-level field",
     lambda a: _campaign(a["mutation"], xyz=1), ["xyz: got 1; unknown field 'xyz'"]),
    ("unknown attack field",
     lambda a: _campaign({**a["mutation"], "xyz": 1}),
     ["attacks[0].xyz: got 1; unknown field 'xyz'"]),
    ("unknown field in a later attack",
     lambda a: _campaign(a["mutation"], {**a["replay"], "xyz": 1}),
     ["attacks[1].xyz: got 1; unknown field 'xyz'"]),
    ("unknown bias field",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "constant", "b": 1, "xyz": 2}}),
     ["attacks[0].bias.xyz: got 2; unknown field 'xyz'"]),
    ("unknown mechanism field",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "replay", "xyz": 1}}),
     ["attacks[0].mechanism.xyz: got 1; unknown field 'xyz'"]),
    ("unknown field for a plain mechanism",
     lambda a: _campaign({**a["jamming"], "mechanism": {"kind": "jamming", "delay_s": 1}}),
     ["attacks[0].mechanism.delay_s: got 1; unknown field 'delay_s'"]),
    ("missing bias for mutation",
     lambda a: _campaign({k: v for k, v in a["mutation"].items() if k != "bias"}),
     ["attacks[0].bias: not given; a mutation attack by 'mitm' needs a bias"]),
    ("missing bias for spoofed flooding",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "flooding"}}),
     ["attacks[0].bias: not given; a fabrication attack by 'flooding' needs a bias"]),
    ("bias given for jamming",
     lambda a: _campaign({**a["jamming"], "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0].bias: got {'kind': 'constant', 'b': 1.0}; 'jamming' with operation "
      "'delivery_prevention' takes no bias (it does not change payload values)"]),
    ("bias given for replay",
     lambda a: _campaign({**a["replay"], "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0].bias: got {'kind': 'constant', 'b': 1.0}; 'replay' with operation "
      "'fabrication' takes no bias (it does not change payload values)"]),
    ("bias given for non-spoofed flooding",
     lambda a: _campaign({**a["jamming"], "mechanism": "flooding",
                          "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0].bias: got {'kind': 'constant', 'b': 1.0}; 'flooding' with operation "
      "'delivery_prevention' takes no bias (it does not change payload values)"]),
    ("cluster without period_s",
     lambda a: _campaign({k: v for k, v in a["replay"].items() if k != "period_s"}),
     ["attacks[0].period_s: not given; a cluster attack needs period_s"]),
    ("cluster without duration_s",
     lambda a: _campaign({k: v for k, v in a["replay"].items() if k != "duration_s"}),
     ["attacks[0].duration_s: not given; a cluster attack needs duration_s"]),
    ("cluster with duration_s == period_s",
     lambda a: _campaign({**a["replay"], "duration_s": 10.0}),
     ["attacks[0].duration_s: got 10.0; a cluster attack needs duration_s < period_s (period_s "
      "= 10.0)"]),
    ("cluster with duration_s > period_s",
     lambda a: _campaign({**a["replay"], "duration_s": 12.0}),
     ["attacks[0].duration_s: got 12.0; a cluster attack needs duration_s < period_s (period_s "
      "= 10.0)"]),
    ("discrete without period_s",
     lambda a: _campaign({k: v for k, v in a["jamming"].items() if k != "period_s"}),
     ["attacks[0].period_s: not given; a discrete attack needs period_s"]),
    ("continuous with period_s",
     lambda a: _campaign({**a["mutation"], "period_s": 2.0}),
     ["attacks[0].period_s: got 2.0; a continuous attack takes no period_s or duration_s"]),
    ("end_s not after start_s",
     lambda a: _campaign({**a["mutation"], "end_s": 10.0}),
     ["attacks[0].end_s: got 10.0; end_s must be after start_s (start_s = 10.0)"]),
    ("negative start_s",
     lambda a: _campaign({**a["mutation"], "start_s": -1.0}),
     ["attacks[0].start_s: got -1.0; out of range: must be within [0, 1e6] s"]),
    ("jamming + mutation",
     lambda a: _campaign({**a["mutation"], "mechanism": "jamming"}),
     ["attacks[0].operation: got 'mutation'; mechanism 'jamming' cannot perform operation "
      "'mutation' (it can: delivery_prevention)"]),
    ("replay + mutation",
     lambda a: _campaign({**a["mutation"], "mechanism": "replay"}),
     ["attacks[0].operation: got 'mutation'; mechanism 'replay' cannot perform operation "
      "'mutation' (it can: fabrication)"]),
    ("falsification + fabrication",
     lambda a: _campaign({**a["mutation"], "operation": "fabrication",
                          "mechanism": "falsification"}),
     ["attacks[0].operation: got 'fabrication'; mechanism 'falsification' cannot perform "
      "operation 'fabrication' (it can: mutation)"]),
    ("mitm + delivery_prevention",
     lambda a: _campaign({**a["jamming"], "mechanism": "mitm"}),
     ["attacks[0].operation: got 'delivery_prevention'; mechanism 'mitm' cannot perform "
      "operation 'delivery_prevention' (it can: fabrication, mutation)"]),
    ("unknown operation",
     lambda a: _campaign({**a["mutation"], "operation": "teleport"}),
     ["attacks[0].operation: got 'teleport'; expected one of 'mutation', 'fabrication', "
      "'delivery_prevention'"]),
    ("unknown frequency",
     lambda a: _campaign({**a["mutation"], "frequency": "sometimes"}),
     ["attacks[0].frequency: got 'sometimes'; expected one of 'discrete', 'cluster', "
      "'continuous'"]),
    ("unknown mechanism kind",
     lambda a: _campaign({**a["mutation"], "mechanism": "telepathy"}),
     ["attacks[0].mechanism: got 'telepathy'; unknown mechanism 'telepathy'", "jamming"]),
    ("unknown mechanism kind in a mapping",
     lambda a: _campaign({**a["mutation"], "mechanism": {"kind": "telepathy"}}),
     ["attacks[0].mechanism.kind: got 'telepathy'; unknown mechanism 'telepathy'", "jamming"]),
    ("mechanism without kind",
     lambda a: _campaign({**a["mutation"], "mechanism": {"delay_s": 1}}),
     ["attacks[0].mechanism.kind: not given; mechanism needs a 'kind' (one of: ", "jamming"]),
    ("mechanism of the wrong type",
     lambda a: _campaign({**a["mutation"], "mechanism": 5}),
     ["attacks[0].mechanism: got 5; mechanism must be a name or a mapping with 'kind'"]),
    ("mechanism parameter out of range",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "replay", "delay_s": -1}}),
     ["attacks[0].mechanism.delay_s: got -1; out of range: must be within [0.1, 50] s"]),
    ("unknown bias kind",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "exponential", "b": 1}}),
     ["attacks[0].bias.kind: got 'exponential'; expected one of 'constant', 'linear', "
      "'sinusoidal', 'random', 'floor', 'scale'"]),
    ("random bias low == high",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "random", "low": 1, "high": 1}}),
     ["attacks[0].bias.high: got 1.0; random bias needs low < high (low = 1.0)"]),
    ("random bias low > high",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "random", "low": 2, "high": -1}}),
     ["attacks[0].bias.high: got -1.0; random bias needs low < high (low = 2.0)"]),
    ("sinusoidal bias without f",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "sinusoidal", "b": 1}}),
     ["attacks[0].bias.f: not given; bias kind 'sinusoidal' needs the parameter 'f'"]),
    ("constant bias with a stray f",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "constant", "b": 1, "f": 2}}),
     ["attacks[0].bias.f: got 2.0; bias kind 'constant' takes no parameter 'f'"]),
    ("NaN bias",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "constant", "b": math.nan}}),
     ["attacks[0].bias.b: got nan; not a finite number: must be within [-1000, 1000]"]),
    ("inf bias",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "linear", "b": -math.inf}}),
     ["attacks[0].bias.b: got -inf; not a finite number: must be within [-1000, 1000]"]),
    ("NaN random bound",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "random", "low": math.nan,
                                                    "high": 1}}),
     ["attacks[0].bias.low: got nan; not a finite number: must be within [-1000, 1000]"]),
    ("inf start_s",
     lambda a: _campaign({**a["mutation"], "start_s": math.inf}),
     ["attacks[0].start_s: got inf; not a finite number: must be within [0, 1e6] s"]),
    ("NaN end_s",
     lambda a: _campaign({**a["mutation"], "end_s": math.nan}),
     ["attacks[0].end_s: got nan; not a finite number: must be within (0, 1e6] s"]),
    ("inf period_s",
     lambda a: _campaign({**a["replay"], "period_s": math.inf}),
     ["attacks[0].period_s: got inf; not a finite number: must be within [0.01, 1e6] s"]),
    ("NaN duration_s",
     lambda a: _campaign({**a["replay"], "duration_s": math.nan}),
     ["attacks[0].duration_s: got nan; not a finite number: must be within [0.01, 1e6] s"]),
    ("NaN mechanism parameter",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "replay", "delay_s": math.nan}}),
     ["attacks[0].mechanism.delay_s: got nan; not a finite number: must be within [0.1, 50] s"]),
    ("inf mechanism parameter",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "flooding",
                                                       "burst_rate_hz": math.inf},
                          "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0].mechanism.burst_rate_hz: got inf; not a finite number: must be within [1, "
      "1e6] Hz"]),
    ("duplicate attack names",
     lambda a: _campaign(a["mutation"], {**a["replay"], "name": a["mutation"]["name"]}),
     ["attacks[1].name: got 'mut'; attack name 'mut' appears twice (also attacks[0])"]),
    ("reserved name benign",
     lambda a: _campaign({**a["mutation"], "name": "benign"}),
     ["attacks[0].name: got 'benign'; 'benign' is reserved for the run without attack"]),
    ("empty name",
     lambda a: _campaign({**a["mutation"], "name": ""}),
     ["attacks[0].name: got ''; String should have at least 1 character"]),
    ("empty attacks list", lambda a: _campaign(),
     ["attacks: got []; List should have at least 1 item after validation, not 0"]),
    ("no attacks key", lambda a: {"description": "x"}, ["attacks: not given; a required field"]),
    ("attacks not a list", lambda a: {"attacks": {"a": 1}},
     ["attacks: got {'a': 1}; expected a valid list"]),
    ("missing operation",
     lambda a: _campaign({k: v for k, v in a["mutation"].items() if k != "operation"}),
     ["attacks[0].operation: not given; a required field"]),
]


@pytest.mark.parametrize(("mutate", "expected"), [(m, e) for _, m, e in BAD_CASES],
                         ids=[c[0] for c in BAD_CASES])
def test_bad_campaign_names_the_problem(attack: dict[str, dict[str, Any]], mutate: Mut,
                                        expected: list[str]) -> None:
    msg = _err(mutate(attack))
    for part in expected:
        assert part in msg, f"{part!r} not in {msg!r}"


def test_valid_base_attacks_are_valid(attack: dict[str, dict[str, Any]]) -> None:
    """The starting points of BAD_CASES are valid, so each case fails for its own reason."""
    c = parse_campaign(_campaign(*attack.values()))
    assert [a.name for a in c.attacks] == ["mut", "rep", "jam"]


def test_every_error_is_reported(attack: dict[str, dict[str, Any]]) -> None:
    msg = _err(_campaign({**attack["mutation"], "xyz": 1}, {**attack["replay"], "abc": 2},
                         foo=3))
    assert "attacks[0].xyz: got 1; unknown field 'xyz'" in msg
    assert "attacks[1].abc: got 2; unknown field 'abc'" in msg
    assert "foo: got 3; unknown field 'foo'" in msg


@pytest.mark.parametrize("data", [[], [1, 2], "attacks", 3, None])
def test_top_level_not_a_mapping(data: Any) -> None:
    assert "top level must be a mapping" in _err(data)


def test_nan_in_json_file(tmp_path: Path) -> None:
    p = tmp_path / "nan.json"
    p.write_text('{"attacks": [{"name": "a", "operation": "mutation", "frequency": '
                 '"continuous", "mechanism": "mitm", "bias": {"kind": "constant", "b": NaN}}]}')
    with pytest.raises(CampaignError, match=r"attacks\[0\]\.bias\.b: got nan; not a finite"):
        load_campaign(p)


def test_inf_in_yaml_file(tmp_path: Path) -> None:
    p = tmp_path / "inf.yaml"
    p.write_text("attacks:\n  - {name: a, operation: mutation, frequency: continuous,\n"
                 "     mechanism: mitm, start_s: .inf, bias: {kind: constant, b: 1}}\n")
    with pytest.raises(CampaignError, match=r"attacks\[0\]\.start_s: got inf; not a finite"):
        load_campaign(p)


@pytest.mark.parametrize(("name", "text"), [
    ("broken.yaml", "attacks: [unclosed\n  - {a: "),
    ("tabs.yml", "attacks:\n\t- x\n"),
])
def test_file_that_is_not_yaml(tmp_path: Path, name: str, text: str) -> None:
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(CampaignError, match=r"is not valid YA?ML: "):
        load_campaign(p)


def test_file_that_is_not_json(tmp_path: Path) -> None:
    p = tmp_path / "broken.json"
    p.write_text("{attacks: ")
    with pytest.raises(CampaignError, match="is not valid JSON"):
        load_campaign(p)


def test_binary_file_gives_campaign_error(tmp_path: Path) -> None:
    p = tmp_path / "binary.yaml"
    p.write_bytes(b"\xff\xfe\x00\x81attacks\x80\n")
    with pytest.raises(CampaignError, match="binary.yaml"):
        load_campaign(p)


@pytest.mark.parametrize("text", ["hello\n", "- a\n- b\n", "", "42\n"])
def test_yaml_top_level_not_a_mapping(tmp_path: Path, text: str) -> None:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(CampaignError, match="top level must be a mapping"):
        load_campaign(p)


def test_json_top_level_not_a_mapping(tmp_path: Path) -> None:
    p = tmp_path / "c.json"
    p.write_text("[1, 2]")
    with pytest.raises(CampaignError, match="top level must be a mapping"):
        load_campaign(p)


@pytest.mark.parametrize("name", ["c.txt", "c.toml", "c", "c.yaml.bak"])
def test_wrong_suffix(tmp_path: Path, name: str) -> None:
    p = tmp_path / name
    p.write_text(YAML_CAMPAIGN)
    with pytest.raises(CampaignError, match=r"must end in \.yaml, \.yml or \.json"):
        load_campaign(p)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(CampaignError, match="not found"):
        load_campaign(tmp_path / "nope.yaml")
    with pytest.raises(CampaignError, match="not found"):
        load_campaign(tmp_path)  # a directory is not a campaign file


def test_file_error_names_the_file(tmp_path: Path, attack: dict[str, dict[str, Any]]) -> None:
    p = tmp_path / "named.json"
    p.write_text(json.dumps(_campaign({**attack["mutation"], "xyz": 1})))
    with pytest.raises(CampaignError) as exc:
        load_campaign(p)
    assert str(p) in str(exc.value)
    assert "attacks[0].xyz: got 1; unknown field 'xyz'" in str(exc.value)


def test_unknown_builtin_campaign_lists_the_available_ones() -> None:
    with pytest.raises(CampaignError, match="taxonomy"):
        builtin_campaign("no-such-suite")


# --------------------------------------------------------------------------- impact


def _mutation(bias: dict[str, Any], **kw: Any) -> AttackSpec:
    return AttackSpec.model_validate({"name": "x", "operation": "mutation",
                                      "frequency": "continuous", "mechanism": "mitm",
                                      "bias": bias, **kw})


@pytest.mark.parametrize(("bias", "impact"), [
    ({"kind": "constant", "b": 0.5}, "collision"),
    ({"kind": "constant", "b": -0.5}, "efficiency"),
    ({"kind": "linear", "b": 0.01}, "collision"),
    ({"kind": "linear", "b": -0.01}, "efficiency"),
    ({"kind": "sinusoidal", "b": 1.0, "f": 0.5}, "instability"),
    ({"kind": "sinusoidal", "b": -3.0, "f": 2.0}, "instability"),
    ({"kind": "random", "low": -2.0, "high": 2.0}, "instability"),
    ({"kind": "random", "low": -1.0, "high": 3.0}, "collision"),
    ({"kind": "random", "low": -3.0, "high": 1.0}, "efficiency"),
    ({"kind": "constant", "b": 0.0}, "instability"),
])
def test_impact_derived_from_bias(bias: dict[str, Any], impact: str) -> None:
    a = _mutation(bias)
    assert a.impact is None
    assert a.derived_impact == impact


@pytest.mark.parametrize("impact", ["collision", "efficiency", "instability"])
def test_explicit_impact_is_kept(impact: str) -> None:
    # a positive constant would derive "collision"; an explicit impact wins
    a = _mutation({"kind": "constant", "b": 2.0}, impact=impact)
    assert a.impact == impact
    assert a.derived_impact == impact


def test_impact_without_bias_is_instability(attack: dict[str, dict[str, Any]]) -> None:
    assert AttackSpec.model_validate(attack["jamming"]).derived_impact == "instability"
    assert AttackSpec.model_validate(attack["replay"]).derived_impact == "instability"


def test_bad_impact_is_rejected(attack: dict[str, dict[str, Any]]) -> None:
    assert "attacks[0].impact" in _err(_campaign({**attack["mutation"], "impact": "chaos"}))


# --------------------------------------------------------------------------- round trip

# the whole valid ranges (see raccon.attacks.spec: MAX_BIAS, MAX_BIAS_FREQ_RAD_S, MIN_PERIOD_S)
_finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
_pos = st.floats(min_value=1e-3, max_value=1e5, allow_nan=False, allow_infinity=False)
_period = st.floats(min_value=0.02, max_value=1e5, allow_nan=False, allow_infinity=False)

_MECH_PARAMS: dict[str, st.SearchStrategy[dict[str, Any]]] = {
    "falsification": st.just({}),
    "jamming": st.just({}),
    "misdirection": st.just({}),
    "flooding": st.fixed_dictionaries({}, optional={
        "burst_rate_hz": st.floats(min_value=1, max_value=1e6),
        "spoof_sender": st.none() | st.booleans(),
    }),
    "masquerade": st.fixed_dictionaries({}, optional={
        "rate_hz": st.floats(min_value=0.01, max_value=100),
        "seq_jump": st.integers(1, 1_000_000),
        "phase_s": st.floats(min_value=0, max_value=10),
    }),
    "mitm": st.fixed_dictionaries({}, optional={
        "rate_hz": st.floats(min_value=0.01, max_value=100),
        "seq_jump": st.integers(1, 1_000_000),
        "phase_s": st.floats(min_value=0, max_value=10),
    }),
    "replay": st.fixed_dictionaries({}, optional={
        "delay_s": st.floats(min_value=0.1, max_value=50),
        "rate_hz": st.floats(min_value=0.01, max_value=100),
        "seq_jump": st.integers(1, 1_000_000),
        "phase_s": st.floats(min_value=0, max_value=10),
    }),
}
_PAIRS = sorted((name, op) for name, m in MECHANISMS.items() for op in m.operations
                if name in _MECH_PARAMS)


@st.composite
def _bias(draw: st.DrawFn) -> dict[str, Any]:
    kind = draw(st.sampled_from(["constant", "linear", "sinusoidal", "random"]))
    if kind in ("constant", "linear"):
        return {"kind": kind, "b": draw(_finite)}
    if kind == "sinusoidal":
        return {"kind": kind, "b": draw(_finite), "f": draw(_finite)}
    lo, hi = sorted(draw(st.lists(_finite, min_size=2, max_size=2, unique=True)))
    return {"kind": kind, "low": lo, "high": hi}


@st.composite
def attack_specs(draw: st.DrawFn) -> AttackSpec:
    kind, op = draw(st.sampled_from(_PAIRS))
    mech = {"kind": kind, **draw(_MECH_PARAMS[kind])}
    d: dict[str, Any] = {
        "name": draw(st.text(min_size=1, max_size=30)),
        "operation": op,
        "frequency": draw(st.sampled_from(["continuous", "cluster", "discrete"])),
        "mechanism": draw(st.sampled_from([mech, kind])) if len(mech) == 1 else mech,
        "start_s": draw(st.floats(min_value=0, max_value=1e5)),
        "field": draw(st.sampled_from(["acceleration", "speed"])),
    }
    if draw(st.booleans()):
        d["end_s"] = d["start_s"] + draw(_pos)
    if d["frequency"] == "cluster":
        d["period_s"] = draw(_period)
        d["duration_s"] = draw(st.floats(min_value=0.01, max_value=0.99 * d["period_s"]))
    elif d["frequency"] == "discrete":
        d["period_s"] = draw(_period)
    if draw(st.booleans()):
        d["impact"] = draw(st.sampled_from(["collision", "efficiency", "instability"]))
    if draw(st.booleans()):
        d["description"] = draw(st.text(max_size=40))
    params = MECHANISMS[kind].params_model.model_validate(mech)
    probe = AttackSpec.model_construct(operation=op, frequency=d["frequency"], mechanism=params)
    if MECHANISMS[kind].requires_bias(probe):
        d["bias"] = draw(_bias())
    return AttackSpec.model_validate(d)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(attack_specs())
def test_spec_json_round_trip(spec: AttackSpec) -> None:
    text = spec.model_dump_json()
    back = AttackSpec.model_validate_json(text)
    assert back == spec
    assert type(back.mechanism) is type(spec.mechanism)
    assert back.mechanism.model_dump() == spec.mechanism.model_dump()
    # the mechanism's parameters are serialised, not just its kind
    dumped = json.loads(text)["mechanism"]
    assert set(dumped) == set(type(spec.mechanism).model_fields)
    assert back.derived_impact == spec.derived_impact
    # and as a campaign through the file-level parser
    assert parse_campaign(json.loads(Campaign(attacks=[spec]).model_dump_json())).attacks == [
        spec]


def test_round_trip_keeps_replay_delay() -> None:
    spec = AttackSpec.model_validate({"name": "r", "operation": "fabrication",
                                      "frequency": "continuous",
                                      "mechanism": {"kind": "replay", "delay_s": 7.25,
                                                    "seq_jump": 3}})
    back = AttackSpec.model_validate_json(spec.model_dump_json())
    assert isinstance(back.mechanism, ReplayParams)
    assert back.mechanism.delay_s == 7.25 and back.mechanism.seq_jump == 3
    assert back == spec


# --------------------------------------------------------------------------- taxonomy suite


def test_taxonomy_suite_covers_everything() -> None:
    c = builtin_campaign("taxonomy")
    attacks = c.attacks
    assert {a.operation for a in attacks} == set(
        typing.get_args(AttackSpec.model_fields["operation"].annotation))
    assert {a.frequency for a in attacks} == set(
        typing.get_args(AttackSpec.model_fields["frequency"].annotation))
    assert {a.bias.kind for a in attacks if a.bias is not None} == set(
        typing.get_args(Bias.model_fields["kind"].annotation))
    assert {a.mechanism.kind for a in attacks} == set(MECHANISMS)
    # every mechanism/operation pair a mechanism declares is exercised
    assert {(a.mechanism.kind, a.operation) for a in attacks} == {
        (n, op) for n, m in MECHANISMS.items() for op in m.operations}
    assert {a.derived_impact for a in attacks} == {"collision", "efficiency", "instability"}
    assert {a.field for a in attacks} == {"acceleration", "speed"}
    assert len({a.name for a in attacks}) == len(attacks)


def test_builtin_demo_suite_loads() -> None:
    c = builtin_campaign("demo")
    assert len(c.attacks) >= 1
