"""RACCON inside SUMO, tested against SUMO itself (libsumo, the ``sumo`` extra; CI sets
``RACCON_REQUIRE_SUMO`` so that they run rather than skip).

A small scenario is built here with SUMO's netconvert: two edges (25 then 12 m/s, so the
leader brakes where they meet), a leader, and a SUMO car that departs behind raccon's string.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from raccon.attacks.spec import AttackSpec
from raccon.cli import main
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.leader import LeaderTrajectory
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import Strategy, make_strategy

if os.environ.get("RACCON_REQUIRE_SUMO"):  # CI: these tests run, never skip
    import sumo

    from raccon.sumo.cosim import libsumo

    libsumo()
else:
    sumo = pytest.importorskip("sumo")
    pytest.importorskip("raccon.sumo.cosim").libsumo()  # the extra's libsumo, quietly

from raccon.sumo.cosim import (  # noqa: E402  (after the skip: needs the extra)
    BUILTIN_SCENARIOS,
    SumoBridge,
    SumoError,
    SumoScenario,
    resolve_sumocfg,
)

ENV = ENVIRONMENTS["highway-day-clear"]
WORLD = WorldConfig()

ROUTES = """<routes>
    <vType id="car" length="4.6" minGap="2.5" accel="2.0" decel="4.5" sigma="0" tau="1.0"
           speedFactor="1.3"/>
    <vType id="lead" length="7.0" minGap="2.5" accel="1.5" decel="3.0" sigma="0" maxSpeed="20"/>
    <route id="r" edges="fast slow"/>
    <vehicle id="lead" type="lead" route="r" depart="1" departSpeed="20"/>
    <vehicle id="behind" type="car" route="r" depart="4" departSpeed="20"/>
</routes>
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sumo")
    (d / "n.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="500" '
                                 'y="0"/><node id="c" x="1100" y="0"/></nodes>')
    (d / "n.edg.xml").write_text('<edges><edge id="fast" from="a" to="b" numLanes="1" '
                                 'speed="25"/><edge id="slow" from="b" to="c" numLanes="1" '
                                 'speed="12"/></edges>')
    netconvert = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    subprocess.run([str(netconvert), "-n", str(d / "n.nod.xml"), "-e", str(d / "n.edg.xml"),
                    "-o", str(d / "n.net.xml"), "--no-turnarounds", "true"], check=True,
                   capture_output=True)
    (d / "r.rou.xml").write_text(ROUTES)
    cfg = d / "small.sumocfg"
    cfg.write_text('<configuration><input><net-file value="n.net.xml"/><route-files '
                   'value="r.rou.xml"/></input></configuration>')
    return cfg


@pytest.fixture(scope="module")
def two_lanes(small: Path) -> Path:
    """The small scenario with a second lane on its first edge, where a car ("cutter")
    drives beside raccon's string, its lane changes left to the test."""
    d = small.parent
    edges = (d / "n.edg.xml").read_text().replace('numLanes="1" speed="25"',
                                                 'numLanes="2" speed="25"')
    (d / "n2.edg.xml").write_text(edges)
    netconvert = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    subprocess.run([str(netconvert), "-n", str(d / "n.nod.xml"), "-e", str(d / "n2.edg.xml"),
                    "-o", str(d / "n2.net.xml"), "--no-turnarounds", "true"], check=True,
                   capture_output=True)
    (d / "r2.rou.xml").write_text(ROUTES.replace(
        "</routes>", '    <vehicle id="cutter" type="car" route="r" depart="5" departLane="1"'
        ' departSpeed="20"/>\n</routes>'))
    cfg = d / "two.sumocfg"
    cfg.write_text('<configuration><input><net-file value="n2.net.xml"/><route-files '
                   'value="r2.rou.xml"/></input></configuration>')
    return cfg


class Recorder(SumoBridge):
    """The bridge, noting each step what SUMO says of the vehicles (and doing ``act``)."""

    def __init__(self, *args: Any, act: Any = None) -> None:
        super().__init__(*args)
        self.seen: list[tuple[float, ...]] = []
        self.act = act

    def before_step(self, k: int, t: float) -> bool:
        if self.act is not None:
            self.act(self, k)
        go = super().before_step(k, t)
        veh = self.ls.vehicle
        behind = veh.getSpeed("behind") if self._present("behind") else np.nan
        self.seen.append((t, veh.getDistance("raccon.1"), behind))
        return go


def co_drive(cfg: Path, strategy: Strategy, attack: AttackSpec | None = None,
             seconds: float = 30.0, act: Any = None) -> tuple[Any, Recorder]:
    with Recorder(SumoScenario(cfg, "lead"), WORLD, 0, act=act) as bridge:
        lead = bridge.wait_for_room(ENV.d_max_mps2, seconds, strategy.equilibrium_gap_m)
        res = simulate([Scenario(ENV, attack, 0, lead)], strategy, WORLD, seconds,
                       cosim=bridge)
        bridge.final = bridge.report()  # type: ignore[attr-defined]
    return res, bridge


def fake_braking() -> AttackSpec:
    """Messages that say the leader brakes at 3 m/s^2 from 10 s on: the ego brakes."""
    return AttackSpec.model_validate({
        "name": "fake-braking", "operation": "mutation", "frequency": "continuous",
        "bias": {"kind": "constant", "b": -3.0}, "start_s": 10, "mechanism": "falsification"})


@pytest.mark.parametrize("strategy", ["naive_cacc", "raccon"])
def test_the_string_in_sumo_is_raccons_world_following_sumos_leader(
        small: Path, strategy: str, tmp_path: Path) -> None:
    """The co-simulated drive is, bit for bit, raccon's own drive behind the leader SUMO
    drove (its trace replayed through simulate), for a compiled law and for RACCON's
    step-by-step one; SUMO has each vehicle of the string where raccon has it."""
    from tests.onboard.conftest import write_bundle

    bundle = write_bundle(tmp_path / "m") if strategy == "raccon" else None

    def strat() -> Strategy:
        return make_strategy(strategy, model=bundle)

    res, bridge = co_drive(small, strat())
    lead = bridge.arr["lead"][0]  # type: ignore[index]
    n = lead.shape[1]
    trace = LeaderTrajectory(WORLD.dt_s, lead[1].copy(), lead[2].copy(), lead[0].copy(),
                             "replayed")
    assert np.ptp(trace.speed_mps) > 5.0  # the leader did brake for the slow edge
    ref = simulate([Scenario(ENV, None, 0, trace)], strat(), WORLD, 30.0)
    np.testing.assert_array_equal(res.metrics, ref.metrics)
    np.testing.assert_array_equal(res.string, ref.string)
    assert n == 3001 and res.metrics[0, lay.K_STEPS] == 3000
    # SUMO's odometer of raccon's ego moved as raccon's ego did, every step
    seen = np.array(bridge.seen)
    assert bridge.final["max_gap_difference_m"] < 1e-9  # type: ignore[attr-defined]
    assert bridge.final["end"] == "duration"  # type: ignore[attr-defined]
    assert seen[-1, 1] > 500.0  # it crossed from one edge to the next


def test_the_traffic_behind_reacts_to_the_string(small: Path) -> None:
    """SUMO's car behind follows raccon's ego: when an attack makes the ego brake, it
    brakes too, and its speed differs from the benign drive's only once the attack began."""
    ref, benign = co_drive(small, make_strategy("naive_cacc"))
    res, attacked = co_drive(small, make_strategy("naive_cacc"), fake_braking())
    b, a = np.array(benign.seen), np.array(attacked.seen)
    assert np.isfinite(b[-100:, 2]).all()  # the car behind was there
    differs = np.flatnonzero(np.abs(a[:, 2] - b[:, 2]) > 1e-9)
    assert differs.size > 0
    window = res.attack_window(0, len(a))
    start = np.flatnonzero(window)[0] * WORLD.dt_s
    assert a[differs[0], 0] > start  # not before the ego itself was attacked
    # the attack did bite: the ego fell back
    assert res.metrics[0, lay.K_THW_MAX] > ref.metrics[0, lay.K_THW_MAX] + 0.02


class Traffic(SumoBridge):
    """The bridge, noting each step the summed speed of SUMO's own vehicles (not the leader
    nor raccon's string)."""

    def __init__(self, *args: Any) -> None:
        super().__init__(*args)
        self.speeds: list[float] = []

    def before_step(self, k: int, t: float) -> bool:
        go = super().before_step(k, t)
        veh, mine = self.ls.vehicle, {self.scenario.leader, *self.followers}
        self.speeds.append(sum(veh.getSpeed(v) for v in veh.getIDList() if v not in mine))
        return go


def test_an_attacked_run_meets_its_benign_runs_leader_in_the_shipped_scenario() -> None:
    """SUMO draws a vehicle's dawdling from its lane's random numbers, shared with the
    traffic behind raccon's string; the shipped scenario drives without dawdling, so when an
    attack makes the ego fall back and the traffic behind it moves otherwise, the leader is
    the benign run's to the last bit. (With the trucks' sigma 0.5 of before, the two leaders
    parted within this 150 s drive: half its steps differed.)"""
    scenario = SumoScenario(BUILTIN_SCENARIOS["highway-waves"], "leader")
    seen = []
    for attack in (None, fake_braking()):
        strategy = make_strategy("naive_cacc")
        with Traffic(scenario, WORLD, 3) as bridge:
            lead = bridge.wait_for_room(ENV.d_max_mps2, 150.0, strategy.equilibrium_gap_m)
            res = simulate([Scenario(ENV, attack, 3, lead)], strategy, WORLD, 150.0,
                           cosim=bridge)
            assert bridge.report()["end"] == "duration"
            seen.append((bridge.lead_table(15001), np.array(bridge.speeds), res))
    (benign, traffic_b, res_b), (attacked, traffic_a, res_a) = seen
    # the attack bit, and the traffic behind moved otherwise
    assert res_a.metrics[0, lay.K_THW_MAX] > res_b.metrics[0, lay.K_THW_MAX] + 0.1
    assert np.abs(traffic_a - traffic_b).max() > 0.1
    np.testing.assert_array_equal(attacked.position_m, benign.position_m)
    np.testing.assert_array_equal(attacked.speed_mps, benign.speed_mps)


def test_a_cut_in_ends_the_drive_and_says_who(two_lanes: Path) -> None:
    """A SUMO car that changes lanes into the gap between the leader and the ego (here
    moved there from the next lane at 10 s) ends the drive: raccon's radar would see it."""
    def cut_in(bridge: SumoBridge, k: int) -> None:
        veh = bridge.ls.vehicle
        if k == 400:  # it departed at 5 s; from now on it changes lanes when told
            veh.setLaneChangeMode("cutter", 0)
        if k == 1000:
            pos = veh.getLanePosition("lead") - veh.getLength("lead") - 3.0
            lane = veh.getLaneID("lead")
            other = lane[:-1] + ("1" if lane.endswith("0") else "0")
            veh.moveTo("cutter", other, pos)  # beside the gap (SUMO sorts a lane's cars
            veh.moveTo("cutter", lane, pos)  # as they enter it): then into it

    res, bridge = co_drive(two_lanes, make_strategy("naive_cacc"), act=cut_in)
    final = bridge.final  # type: ignore[attr-defined]
    assert final["end"] == "cutter cut in ahead of raccon.1"
    assert final["end_t_s"] == pytest.approx(10.0)
    assert res.metrics[0, lay.K_STEPS] == 1000


def test_the_drive_ends_when_the_leader_leaves(small: Path) -> None:
    res, bridge = co_drive(small, make_strategy("naive_cacc"), seconds=200.0)
    final = bridge.final  # type: ignore[attr-defined]
    assert final["end"] == "the leader left the network"
    assert 60.0 < final["end_t_s"] < 120.0
    assert res.metrics[0, lay.K_STEPS] == round(final["end_t_s"] / WORLD.dt_s)
    assert not res.metrics[0, lay.K_COLLIDED]


def test_a_collision_of_the_string_ends_its_drive_not_the_campaign(small: Path) -> None:
    """SUMO's leader stops hard at 15 s (8 m/s^2); messages that hide it (+12 m/s^2 from
    14 s) drive naive CACC into it. The run says so (a collision, its time, SUMO's record of
    it), and SUMO is not blamed for the crashed string standing still in raccon."""
    def emergency_stop(bridge: SumoBridge, k: int) -> None:
        if k == 1500:
            veh = bridge.ls.vehicle
            veh.setDecel("lead", 9.0)
            veh.setEmergencyDecel("lead", 9.0)
            veh.slowDown("lead", 0.0, 2.5)

    hide = AttackSpec.model_validate({
        "name": "hide-braking", "operation": "mutation", "frequency": "continuous",
        "bias": {"kind": "constant", "b": 12.0}, "start_s": 14, "mechanism": "falsification"})
    benign, _ = co_drive(small, make_strategy("naive_cacc"), act=emergency_stop)
    assert benign.metrics[0, lay.K_COLLIDED] == 0.0  # the stop alone is survivable
    res, bridge = co_drive(small, make_strategy("naive_cacc"), hide, act=emergency_stop)
    final = bridge.final  # type: ignore[attr-defined]
    assert res.metrics[0, lay.K_COLLIDED] == 1.0
    t_hit = res.metrics[0, lay.K_COLLISION_T]
    assert 15.0 < t_hit < 20.0
    assert final["end"] == "collision" and final["end_t_s"] == pytest.approx(t_hit + 0.01)
    assert final["collisions"][0]["collider"] == "raccon.1"
    assert final["collisions"][0]["victim"] == "lead"


def test_a_scenario_that_begins_late_waits_from_its_begin(small: Path) -> None:
    """--warmup-s counts from the scenario's begin (a morning peak may begin at 25,200 s)."""
    d = small.parent
    late = ROUTES.replace('depart="1"', 'depart="25201"').replace('depart="4"',
                                                                 'depart="25204"')
    (d / "late.rou.xml").write_text(late)
    cfg = d / "late.sumocfg"
    cfg.write_text('<configuration><input><net-file value="n.net.xml"/><route-files '
                   'value="late.rou.xml"/></input><time><begin value="25200"/></time>'
                   '</configuration>')
    with SumoBridge(SumoScenario(cfg, "lead", warmup_s=60.0), WORLD, 0) as bridge:
        bridge.wait_for_room(ENV.d_max_mps2, 10.0, None)
        assert 25201.0 < bridge.t0 < 25210.0


def test_a_leader_braking_harder_than_the_road_allows_is_flagged(small: Path) -> None:
    """SUMO's leader brakes at 3 m/s^2 for the slow edge; a snowy road gives 2.65: the run
    is flagged as raccon simulate flags a recorded trace, and results say it."""
    snowy = ENVIRONMENTS["highway-day-snowy"]
    scenario = SumoScenario(small, "lead")
    res, extras = scenario.drive([Scenario(snowy, None, 0)], make_strategy("naive_cacc"),
                                 WORLD, 30.0, False, None)
    (extra,) = extras
    assert extra["lead_exceeds_d_max"] is True
    (rec,) = extra["lead_physics"]
    assert rec["env"] == "highway-day-snowy" and rec["peak_decel_mps2"] > 2.7
    assert rec["seed"] == 0
    _, dry = scenario.drive([Scenario(ENV, None, 0)], make_strategy("naive_cacc"), WORLD,
                            30.0, False, None)
    assert dry[0]["lead_exceeds_d_max"] is False and dry[0]["lead_physics"] == []
    # the same leader in both (SUMO does not know raccon's road)
    assert dry[0]["sumo"]["lead_sha256"] == extra["sumo"]["lead_sha256"]


def test_sumos_refusals_become_errors_that_say_when() -> None:
    with SumoBridge(SumoScenario(BUILTIN_SCENARIOS["highway-waves"], "leader",
                                 name="builtin:highway-waves"), WORLD, 0) as bridge, \
            pytest.raises(SumoError, match=r"--sumocfg builtin:highway-waves, --leader "
                          r"leader: SUMO refused a request at 0.00 s: .*nobody"), \
            bridge.sumo_errors():
        bridge.ls.vehicle.getSpeed("nobody")


def test_a_leader_that_is_not_there_is_named(small: Path) -> None:
    with SumoBridge(SumoScenario(small, "nobody", warmup_s=20.0), WORLD, 0) as bridge, \
            pytest.raises(SumoError, match="--leader nobody: .*never entered the network"):
        bridge.wait_for_room(ENV.d_max_mps2, 10.0, None)


def test_scenarios_by_name_or_path_and_clear_errors(tmp_path: Path) -> None:
    assert resolve_sumocfg("builtin:highway-waves") == BUILTIN_SCENARIOS["highway-waves"]
    with pytest.raises(SumoError, match="built-in scenarios are builtin:highway-waves"):
        resolve_sumocfg("builtin:nope")
    with pytest.raises(SumoError, match="no such file"):
        resolve_sumocfg(str(tmp_path / "x.sumocfg"))
    bad = tmp_path / "bad.sumocfg"
    bad.write_text("<configuration><input><net-file value='missing.net.xml'/></input>"
                   "</configuration>")
    with pytest.raises(SumoError, match="SUMO did not start"), \
            SumoBridge(SumoScenario(bad, "x"), WORLD, 0):
        pass


def test_raccon_sumo_writes_what_simulate_writes_whatever_the_workers(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The command on the shipped scenario: results.json and the runs dataset, with each
    run's SUMO side; the same, byte for byte, on 1 and 2 workers."""
    args = ["sumo", "--sumocfg", "builtin:highway-waves", "--attacks", "builtin:demo",
            "--only", "ramp-collision", "--minutes", "1", "--no-traces"]
    assert main([*args, "--workers", "2", "--out", str(tmp_path / "two")]) == 0
    capsys.readouterr()
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "one")]) == 0
    assert "SUMO: 2 drive(s) ended after 60.0 s: their duration" in capsys.readouterr().out
    one = (tmp_path / "one" / "results.json").read_bytes()
    assert one == (tmp_path / "two" / "results.json").read_bytes()
    runs = json.loads(one)["runs"]
    assert [r["attack"] for r in runs] == ["benign", "ramp-collision"]
    for r in runs:
        assert r["lead"] == "sumo:highway.sumocfg:leader"
        assert r["sumo"]["scenario"] == "builtin:highway-waves"  # as named, not a path
        assert r["sumo"]["leader"] == "leader" and r["sumo"]["end"] == "duration"
        assert r["sumo"]["max_gap_difference_m"] < 1e-9
    # the forged acceleration (from 30 s, in the jam's standstill here) closes the gap
    assert runs[1]["min_gap_m"] < runs[0]["min_gap_m"] - 0.02
    from raccon.evaluation.runs_dataset import read_runs

    table = read_runs(tmp_path / "one" / "runs")
    assert table.column("sumo.end").to_pylist() == ["duration", "duration"]


def test_raccon_sumo_refuses_bad_input_in_one_line(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sumo", "--sumocfg", str(tmp_path / "none.sumocfg"),
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--sumocfg" in err and "no such file" in err and "Traceback" not in err
    assert main(["sumo", "--leader", "leadr", "--warmup-s", "300",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--leader leadr: in the first 300 s of highway.sumocfg it never entered" in err
    assert not (tmp_path / "o").exists()  # said before any drive, nothing written
    assert main(["sumo", "--warmup-s", "-1", "--out", str(tmp_path / "o")]) == 2
    assert "--warmup-s: got -1.0" in capsys.readouterr().err
    assert main(["sumo", "--sumo-arg=--step-length=0.1", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--sumo-arg: got '--step-length=0.1'; raccon sets --step-length itself" in err
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_without_the_extra_the_command_names_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "libsumo", None)  # as if not installed
    assert main(["sumo", "--out", str(tmp_path / "o")]) == 2
    assert "'sumo' extra" in capsys.readouterr().err
