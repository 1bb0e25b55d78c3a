"""The paper suites load and name their attacks with the paper's attack keys."""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import pytest

from raccon.attacks.mechanisms import compile_attack
from raccon.attacks.spec import builtin_campaign

SUITES = ["paper-collision", "paper-efficiency", "paper-random-dp", "paper-nday",
          "paper-impact", "closed-loop"]
PAPER_SUITES = {"V": "paper-collision", "VI": "paper-efficiency", "VII": "paper-random-dp"}


@pytest.mark.parametrize("name", SUITES)
def test_suite_loads_and_compiles(name: str) -> None:
    c = builtin_campaign(name)
    assert c.attacks
    for a in c.attacks:
        compile_attack(a)
        # quick runs (2-3 minutes) must see the attack, and cluster/discrete ones repeat
        assert a.start_s <= 30
        if a.period_s is not None:
            assert a.period_s <= 30


def test_suite_files_are_package_data() -> None:
    files = {p.name for p in (resources.files("raccon") / "suites").iterdir()}
    assert {f"{n}.yaml" for n in SUITES} <= files


@pytest.mark.parametrize("table", sorted(PAPER_SUITES))
def test_names_match_paper_keys(table: str, paper_json: Path) -> None:
    spec = json.loads(paper_json.read_text())["tables"][table]
    keys = [a["key"] for a in spec["attacks"]]
    names = [a.name for a in builtin_campaign(PAPER_SUITES[table]).attacks]
    assert names == keys


def test_table_parameters() -> None:
    coll = {a.name: a for a in builtin_campaign("paper-collision").attacks}
    a = coll["continuous linear bias 0.3t"]
    assert a.bias is not None and (a.bias.kind, a.bias.b) == ("linear", 0.3)
    assert a.frequency == "continuous"
    s = coll["cluster bias sin(0.05t)"]
    assert s.bias is not None and (s.bias.b, s.bias.f) == (1.0, 0.05)
    assert all(x.derived_impact == "collision" for x in coll.values())
    eff = builtin_campaign("paper-efficiency").attacks
    assert all(x.bias is not None and x.bias.b is not None and x.bias.b < 0 for x in eff)
    assert all(x.derived_impact == "efficiency" for x in eff)
    dp = {a.name: a for a in builtin_campaign("paper-random-dp").attacks}
    j = dp["intermittent frequency 0.2hz, duration 1.5s"]
    assert (j.operation, j.period_s, j.duration_s) == ("delivery_prevention", 5, 1.5)
    k = dp["intermittent frequency 0.1hz, duration 2s"]
    assert (k.period_s, k.duration_s) == (10, 2)
    full = dp["intermittent frequency 0.2hz, duration 5s"]
    assert full.period_s == 5 and full.duration_s is not None and full.duration_s < 5
    r = dp["discrete random bias {-2.0,2.0}"]
    assert r.bias is not None and (r.bias.low, r.bias.high) == (-2.0, 2.0)


def test_nday_suite() -> None:
    nd = builtin_campaign("paper-nday").attacks
    mitm = [a for a in nd if a.mechanism.kind == "mitm"]
    assert len(mitm) == 1 and mitm[0].bias is not None
    assert (mitm[0].bias.b, mitm[0].bias.f) == (0.8, 0.05)
    jam = [a for a in nd if a.mechanism.kind == "jamming"]
    assert [(a.period_s, a.duration_s) for a in jam] == [(20, 2)]
    flood = [a for a in nd if a.mechanism.kind == "flooding"]
    assert {a.operation for a in flood} == {"delivery_prevention", "fabrication"}
    assert all((a.period_s, a.duration_s) == (10, 2) for a in flood)


def test_impact_suite_spans_the_taxonomy() -> None:
    imp = builtin_campaign("paper-impact").attacks
    assert len(imp) == 12
    grid = {(a.frequency, a.derived_impact) for a in imp if a.operation == "mutation"
            and a.bias is not None and a.bias.kind != "random"}
    assert grid == {(f, i) for f in ("continuous", "cluster", "discrete")
                    for i in ("collision", "efficiency", "instability")}
    assert sum(a.bias is not None and a.bias.kind == "random" for a in imp) == 2
    assert sum(a.operation == "delivery_prevention" for a in imp) == 1


def test_closed_loop_suite() -> None:
    cl = builtin_campaign("closed-loop").attacks
    kinds = {(a.bias.kind, a.bias.b) for a in cl if a.bias is not None}
    assert {("floor", 0.0), ("floor", -1.0), ("scale", 0.0), ("linear", 0.3),
            ("linear", 0.05), ("constant", 2.0)} <= kinds
    assert any(k == ("scale", 2.0) or k == ("scale", 3.0) for k in kinds)
    mechs = {a.mechanism.kind for a in cl}
    assert {"replay", "masquerade", "jamming"} <= mechs
    rep = next(a for a in cl if a.mechanism.kind == "replay")
    assert rep.mechanism.model_dump()["delay_s"] == 3.0 and rep.frequency == "continuous"
    jam = next(a for a in cl if a.mechanism.kind == "jamming")
    assert (jam.frequency, jam.period_s, jam.duration_s) == ("cluster", 30, 5)
