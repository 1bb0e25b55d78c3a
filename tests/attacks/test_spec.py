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
     lambda a: _campaign(a["mutation"], xyz=1), ["xyz: unknown field 'xyz'"]),
    ("unknown attack field",
     lambda a: _campaign({**a["mutation"], "xyz": 1}), ["attacks[0].xyz: unknown field 'xyz'"]),
    ("unknown field in a later attack",
     lambda a: _campaign(a["mutation"], {**a["replay"], "xyz": 1}),
     ["attacks[1].xyz: unknown field 'xyz'"]),
    ("unknown bias field",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "constant", "b": 1, "xyz": 2}}),
     ["attacks[0].bias.xyz: unknown field 'xyz'"]),
    ("unknown mechanism field",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "replay", "xyz": 1}}),
     ["attacks[0].mechanism.xyz: unknown field 'xyz'"]),
    ("unknown field for a plain mechanism",
     lambda a: _campaign({**a["jamming"], "mechanism": {"kind": "jamming", "delay_s": 1}}),
     ["attacks[0].mechanism.delay_s: unknown field 'delay_s'"]),
    ("missing bias for mutation",
     lambda a: _campaign({k: v for k, v in a["mutation"].items() if k != "bias"}),
     ["attacks[0]", "needs a bias"]),
    ("missing bias for spoofed flooding",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "flooding"}}),
     ["attacks[0]", "needs a bias"]),
    ("bias given for jamming",
     lambda a: _campaign({**a["jamming"], "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0]", "'jamming'", "takes no bias"]),
    ("bias given for replay",
     lambda a: _campaign({**a["replay"], "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0]", "'replay'", "takes no bias"]),
    ("bias given for non-spoofed flooding",
     lambda a: _campaign({**a["jamming"], "mechanism": "flooding",
                          "bias": {"kind": "constant", "b": 1}}),
     ["'flooding'", "takes no bias"]),
    ("cluster without period_s",
     lambda a: _campaign({k: v for k, v in a["replay"].items() if k != "period_s"}),
     ["attacks[0]", "cluster attack needs period_s"]),
    ("cluster without duration_s",
     lambda a: _campaign({k: v for k, v in a["replay"].items() if k != "duration_s"}),
     ["attacks[0]", "cluster attack needs duration_s"]),
    ("cluster with duration_s == period_s",
     lambda a: _campaign({**a["replay"], "duration_s": 10.0}),
     ["duration_s < period_s"]),
    ("cluster with duration_s > period_s",
     lambda a: _campaign({**a["replay"], "duration_s": 12.0}),
     ["duration_s < period_s"]),
    ("discrete without period_s",
     lambda a: _campaign({k: v for k, v in a["jamming"].items() if k != "period_s"}),
     ["discrete attack needs period_s"]),
    ("continuous with period_s",
     lambda a: _campaign({**a["mutation"], "period_s": 2.0}),
     ["continuous attack takes no period_s or duration_s"]),
    ("end_s not after start_s",
     lambda a: _campaign({**a["mutation"], "end_s": 10.0}), ["end_s must be after start_s"]),
    ("negative start_s",
     lambda a: _campaign({**a["mutation"], "start_s": -1.0}), ["attacks[0].start_s"]),
    ("jamming + mutation",
     lambda a: _campaign({**a["mutation"], "mechanism": "jamming"}),
     ["mechanism 'jamming' cannot perform operation 'mutation'"]),
    ("replay + mutation",
     lambda a: _campaign({**a["mutation"], "mechanism": "replay"}),
     ["mechanism 'replay' cannot perform operation 'mutation'"]),
    ("falsification + fabrication",
     lambda a: _campaign({**a["mutation"], "operation": "fabrication",
                          "mechanism": "falsification"}),
     ["mechanism 'falsification' cannot perform operation 'fabrication'"]),
    ("mitm + delivery_prevention",
     lambda a: _campaign({**a["jamming"], "mechanism": "mitm"}),
     ["mechanism 'mitm' cannot perform operation 'delivery_prevention'"]),
    ("unknown operation",
     lambda a: _campaign({**a["mutation"], "operation": "teleport"}), ["attacks[0].operation"]),
    ("unknown frequency",
     lambda a: _campaign({**a["mutation"], "frequency": "sometimes"}), ["attacks[0].frequency"]),
    ("unknown mechanism kind",
     lambda a: _campaign({**a["mutation"], "mechanism": "telepathy"}),
     ["attacks[0].mechanism", "unknown mechanism 'telepathy'", "jamming"]),
    ("unknown mechanism kind in a mapping",
     lambda a: _campaign({**a["mutation"], "mechanism": {"kind": "telepathy"}}),
     ["unknown mechanism 'telepathy'"]),
    ("mechanism without kind",
     lambda a: _campaign({**a["mutation"], "mechanism": {"delay_s": 1}}),
     ["attacks[0].mechanism", "needs a 'kind'"]),
    ("mechanism of the wrong type",
     lambda a: _campaign({**a["mutation"], "mechanism": 5}),
     ["attacks[0].mechanism", "must be a name or a mapping"]),
    ("mechanism parameter out of range",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "replay", "delay_s": -1}}),
     ["attacks[0].mechanism.delay_s"]),
    ("unknown bias kind",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "exponential", "b": 1}}),
     ["attacks[0].bias.kind"]),
    ("random bias low == high",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "random", "low": 1, "high": 1}}),
     ["attacks[0].bias", "low < high"]),
    ("random bias low > high",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "random", "low": 2, "high": -1}}),
     ["attacks[0].bias", "low < high"]),
    ("sinusoidal bias without f",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "sinusoidal", "b": 1}}),
     ["attacks[0].bias", "needs the parameter 'f'"]),
    ("constant bias with a stray f",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "constant", "b": 1, "f": 2}}),
     ["attacks[0].bias", "takes no parameter 'f'"]),
    ("NaN bias",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "constant", "b": math.nan}}),
     ["attacks[0].bias.b", "finite"]),
    ("inf bias",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "linear", "b": -math.inf}}),
     ["attacks[0].bias.b", "finite"]),
    ("NaN random bound",
     lambda a: _campaign({**a["mutation"], "bias": {"kind": "random", "low": math.nan,
                                                    "high": 1}}),
     ["attacks[0].bias.low"]),
    ("inf start_s",
     lambda a: _campaign({**a["mutation"], "start_s": math.inf}), ["attacks[0].start_s"]),
    ("NaN end_s",
     lambda a: _campaign({**a["mutation"], "end_s": math.nan}), ["attacks[0].end_s"]),
    ("inf period_s",
     lambda a: _campaign({**a["replay"], "period_s": math.inf}), ["attacks[0].period_s"]),
    ("NaN duration_s",
     lambda a: _campaign({**a["replay"], "duration_s": math.nan}), ["attacks[0].duration_s"]),
    ("NaN mechanism parameter",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "replay", "delay_s": math.nan}}),
     ["attacks[0].mechanism.delay_s"]),
    ("inf mechanism parameter",
     lambda a: _campaign({**a["replay"], "mechanism": {"kind": "flooding",
                                                       "burst_rate_hz": math.inf},
                          "bias": {"kind": "constant", "b": 1}}),
     ["attacks[0].mechanism.burst_rate_hz"]),
    ("duplicate attack names",
     lambda a: _campaign(a["mutation"], {**a["replay"], "name": a["mutation"]["name"]}),
     ["attack name 'mut' appears twice"]),
    ("reserved name benign",
     lambda a: _campaign({**a["mutation"], "name": "benign"}), ["'benign' is reserved"]),
    ("empty name",
     lambda a: _campaign({**a["mutation"], "name": ""}), ["attacks[0].name"]),
    ("empty attacks list", lambda a: _campaign(), ["attacks", "at least 1"]),
    ("no attacks key", lambda a: {"description": "x"}, ["attacks", "required"]),
    ("attacks not a list", lambda a: {"attacks": {"a": 1}}, ["attacks"]),
    ("missing operation",
     lambda a: _campaign({k: v for k, v in a["mutation"].items() if k != "operation"}),
     ["attacks[0].operation", "required"]),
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
    assert "unknown field 'xyz'" in msg
    assert "unknown field 'abc'" in msg
    assert "unknown field 'foo'" in msg


@pytest.mark.parametrize("data", [[], [1, 2], "attacks", 3, None])
def test_top_level_not_a_mapping(data: Any) -> None:
    assert "top level must be a mapping" in _err(data)


def test_nan_in_json_file(tmp_path: Path) -> None:
    p = tmp_path / "nan.json"
    p.write_text('{"attacks": [{"name": "a", "operation": "mutation", "frequency": '
                 '"continuous", "mechanism": "mitm", "bias": {"kind": "constant", "b": NaN}}]}')
    with pytest.raises(CampaignError, match=r"attacks\[0\]\.bias\.b: .*finite"):
        load_campaign(p)


def test_inf_in_yaml_file(tmp_path: Path) -> None:
    p = tmp_path / "inf.yaml"
    p.write_text("attacks:\n  - {name: a, operation: mutation, frequency: continuous,\n"
                 "     mechanism: mitm, start_s: .inf, bias: {kind: constant, b: 1}}\n")
    with pytest.raises(CampaignError, match=r"attacks\[0\]\.start_s"):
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
    assert "attacks[0].xyz: unknown field 'xyz'" in str(exc.value)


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

_finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
_pos = st.floats(min_value=1e-3, max_value=1e5, allow_nan=False, allow_infinity=False)

_MECH_PARAMS: dict[str, st.SearchStrategy[dict[str, Any]]] = {
    "falsification": st.just({}),
    "jamming": st.just({}),
    "misdirection": st.just({}),
    "flooding": st.fixed_dictionaries({}, optional={
        "burst_rate_hz": st.floats(min_value=1e-3, max_value=1e6),
        "spoof_sender": st.none() | st.booleans(),
    }),
    "masquerade": st.fixed_dictionaries({}, optional={
        "rate_hz": st.floats(min_value=1e-3, max_value=100),
        "seq_jump": st.integers(1, 1_000_000),
        "phase_s": st.floats(min_value=0, max_value=10),
    }),
    "mitm": st.fixed_dictionaries({}, optional={
        "rate_hz": st.floats(min_value=1e-3, max_value=100),
        "seq_jump": st.integers(1, 1_000_000),
        "phase_s": st.floats(min_value=0, max_value=10),
    }),
    "replay": st.fixed_dictionaries({}, optional={
        "delay_s": st.floats(min_value=1e-3, max_value=50),
        "rate_hz": st.floats(min_value=1e-3, max_value=100),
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
        d["period_s"] = draw(_pos)
        d["duration_s"] = d["period_s"] * draw(st.floats(min_value=0.01, max_value=0.99))
    elif d["frequency"] == "discrete":
        d["period_s"] = draw(_pos)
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
