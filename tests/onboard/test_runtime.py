"""The on-board runtime: compiled step = numpy reference, robustness, Data Collector, bundles."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raccon.attacks.spec import AttackSpec
from raccon.onboard.bundle import BundleError, load_bundle
from raccon.onboard.collector import COLUMNS, DATA_COLLECTOR_SCHEMA, DataCollector
from raccon.onboard.lag_id import LagIdentifier
from raccon.onboard.runtime import OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.world import layout as lay
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.simulation import Scenario, simulate
from tests.onboard.reference import ReferenceStep

RAMP = AttackSpec(name="ramp", operation="mutation", frequency="continuous", start_s=10,
                  bias={"kind": "linear", "b": 0.3}, mechanism="mitm")
JAM = AttackSpec(name="jam", operation="delivery_prevention", frequency="cluster", start_s=5,
                 period_s=10, duration_s=3, mechanism="jamming")


class _Twin(RacconStrategy):
    """RACCON whose every step is recomputed by the numpy oracle and compared."""

    def start(self, context) -> None:  # type: ignore[no-untyped-def]
        super().start(context)
        self.ref = ReferenceStep(self.runtime)
        self.steps_compared = 0
        self.lag_compared = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        cmd = super().act(obs)
        ref = self.ref.step(obs)
        alive = obs[:, lay.O_ALIVE] > 0.5
        np.testing.assert_allclose(cmd[alive], ref["cmd"][alive], rtol=1e-11, atol=1e-11)
        self.ref.applied(cmd)
        if getattr(self.ref, "share_out", None) is not None:  # the lag bank ran: its outputs
            s = self.runtime.state_
            for name, want in (("lag_used_s", self.ref.lag_out), ("lag_gain", self.ref.gain_out),
                               ("lag_share", self.ref.share_out)):
                np.testing.assert_allclose(s[name][alive], want[alive], rtol=1e-12, atol=1e-12,
                                           err_msg=name)
            self.ref.share_out = None
            self.lag_compared += 1
        np.testing.assert_array_equal(self.runtime.flag_[alive], ref["flag"][alive])
        np.testing.assert_array_equal(self.runtime.out_["mode"][alive], ref["mode"][alive])
        np.testing.assert_array_equal(self.runtime.out_["choice"][alive], ref["choice"][alive])
        # the adaptive thresholds' inputs: the noise ratio's running mean and the settle time
        np.testing.assert_allclose(self.runtime.state_["noise_nis"][alive],
                                   self.ref.nis[alive], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(self.runtime.state_["settle_s"][alive],
                                   self.ref.settle[alive], rtol=0, atol=1e-9)
        self.steps_compared += 1
        return cmd


@pytest.mark.parametrize("mode", ["raccon", "degrade_acc", "raccon_paper"])
@pytest.mark.parametrize("predictor", ["trusted", "paper"])
def test_compiled_step_decides_like_the_numpy_oracle(bundle, mode, predictor) -> None:
    sc = [Scenario(e, a, 1) for e in parse_env_list("highway-day-windy,city-night-rainy")
          for a in (None, RAMP, JAM)]
    strat = _Twin(bundle, predictor=predictor, mode=mode)
    res = simulate(sc, strat, duration_s=40.0)
    assert strat.steps_compared == 4000
    assert res.strategy_results["runs"][0]["model_version"] == bundle.version
    if mode != "degrade_acc":  # the attacks were met: mitigation ran, its branch compared
        assert strat.runtime.counters()["mitigation_steps"].max() > 100
    if mode == "raccon":  # the guard ran, and the lag bank with it
        assert strat.lag_compared == 4000


def test_the_estimators_branch_decides_like_the_numpy_oracle(bundle) -> None:
    """The step computes the Response Estimator and the smooth ACC only when the corrected
    CACC fails the worst-case headway check; the oracle computes every candidate in every
    step. A drive where the estimate is chosen (found in the taxonomy suite) agrees with
    it step by step."""
    from raccon.attacks.spec import builtin_campaign

    attack = next(a for a in builtin_campaign("taxonomy").attacks
                  if a.name == "clus-inst-random-mitm")
    strat = _Twin(bundle)
    simulate([Scenario(ENVIRONMENTS["city-day-rainy"], attack, 1)], strat, duration_s=120.0)
    assert strat.steps_compared == 12000
    choices = strat.runtime.choice_steps_[0]
    assert choices[2] >= 1 and choices[1] > 1000  # the estimate chosen, and c0 most often


def test_compiled_step_counts_a_heavier_cars_brakes_like_the_numpy_oracle(bundle) -> None:
    """A car 20 % heavier than its feed-forward believes: the gain, its phase-in and the
    share of the brakes the guard counts on, compared every step, and the guard's commands
    with them."""
    from raccon.world.config import VehicleConfig, WorldConfig

    world = WorldConfig(vehicle=VehicleConfig(mass_kg=1800.0, controller_mass_kg=1500.0))
    sc = [Scenario(e, a, 1) for e in parse_env_list("highway-day-windy,city-night-rainy")
          for a in (None, RAMP, JAM)]
    strat = _Twin(bundle)
    simulate(sc, strat, world, duration_s=40.0)
    assert strat.lag_compared == 4000
    share = strat.runtime.brake_share_
    assert np.all(np.abs(share - 1500.0 / 1800.0) < 0.02), share


finite_or_not = st.one_of(st.floats(-1e6, 1e6), st.just(np.nan), st.just(np.inf),
                          st.just(-np.inf), st.just(1e308), st.just(-1e308), st.just(5e-324))


#: rows written by hand are open loop: the accelerometer does not follow the commands, which
#: the lag identification reads (rightly) as a very slow actuator; tests of other parts that
#: feed such rows use the nominal lag (the identification is tested in closed loop)
OPEN_LOOP = LagIdentifier(enabled=False)


def _row(i: int, v2v: float, gap: float, vp: float, ve: float, ae: float, radar_new: bool,
         no_comm: bool, d: float) -> np.ndarray:
    obs = np.zeros((1, lay.N_O))
    obs[0, lay.O_T] = i * 0.01
    obs[0, lay.O_V2V_A], obs[0, lay.O_GAP], obs[0, lay.O_VP] = v2v, gap, vp
    obs[0, lay.O_VE], obs[0, lay.O_AE] = ve, ae
    obs[0, lay.O_D_MAX] = d
    obs[0, lay.O_RADAR_NEW] = float(radar_new)
    obs[0, lay.O_NO_COMM] = float(no_comm)
    obs[0, lay.O_MSG_NEW] = 1.0
    obs[0, lay.O_ALIVE] = 1.0
    return obs


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(st.tuples(finite_or_not, finite_or_not, finite_or_not, finite_or_not,
                               finite_or_not, st.booleans(), st.booleans()),
                     min_size=1, max_size=40),
       mode=st.sampled_from(["raccon", "degrade_acc"]))
def test_hostile_inputs_compiled_and_oracle_agree_and_stay_in_limits(bundle, rows, mode
                                                                     ) -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle, mode=mode).reset([env.name])
    ref = ReferenceStep(rt)
    for i, (v2v, gap, vp, ve, ae, radar_new, no_comm) in enumerate(rows):
        obs = _row(i, v2v, gap, vp, ve, ae, radar_new, no_comm, d)
        cmd = rt.step(obs)
        want = ref.step(obs)
        assert np.isfinite(cmd).all()
        assert -d - 1e-9 <= cmd[0] <= 2.5 + 1e-9
        np.testing.assert_allclose(cmd, want["cmd"], rtol=1e-9, atol=1e-9)
        assert bool(rt.out_["sensor_fault"][0]) == bool(want["fault"][0])
        # no non-finite or absurd reading ever reaches the filter state
        for name in ("gap_kf_m", "speed_p_kf_mps", "accel_p_kf_mps2"):
            assert np.isfinite(rt.state_[name]).all()


def test_a_sensor_fault_is_refused_reported_and_degrades_safely(bundle) -> None:
    """One radar sample of 1e308 must not poison the filter; a long outage brakes."""
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle, lag_id=OPEN_LOOP).reset([env.name])
    for i in range(300):  # steady following at 25 m/s
        rt.step(_row(i, 0.0, 14.75, 25.0, 25.0, 0.0, i % 4 == 0, False, d))
    before = rt.state_[["gap_kf_m", "speed_p_kf_mps"]].copy()
    cmd = rt.step(_row(300, 0.0, 1e308, 25.0, 25.0, 0.0, True, False, d))
    assert rt.out_["sensor_fault"][0] == 1.0 and np.isfinite(cmd).all()
    assert abs(rt.state_["gap_kf_m"][0] - before["gap_kf_m"][0]) < 0.5  # only predicted
    assert rt.out_["mode"][0] == 1.0  # a fault is an alarm: mitigation
    for i in range(301, 400):  # the radar recovers: driving resumes on valid readings
        cmd = rt.step(_row(i, 0.0, 14.75, 25.0, 25.0, 0.0, i % 4 == 0, False, d))
    assert rt.out_["sensor_fault"][0] == 0.0 and cmd[0] > -1.0
    for i in range(400, 460):  # 0.6 s without a valid radar reading: decelerate
        cmd = rt.step(_row(i, 0.0, np.nan, np.nan, 25.0, 0.0, True, False, d))
    assert cmd[0] <= -2.0 + 1e-12
    assert rt.counters()["sensor_fault_steps"][0] == 61


def test_absurd_v2v_braking_cannot_pin_the_ego_to_a_standstill(bundle) -> None:
    """A fresh message reporting -1e6 m/s^2 with the leader far ahead: no vehicle reports
    that, so it is dropped as no message (beyond +-30 m/s^2) and flagged, and the ego is not
    held at a standstill by it."""
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    cmds = []
    for i in range(1000):  # 10 s: the leader 200 m ahead at 20 m/s, the ego at 20 m/s
        cmds.append(rt.step(_row(i, -1e6, 200.0, 20.0, 20.0, 0.0, i % 4 == 0, False, d))[0])
    assert rt.out_["mode"][0] == 1.0  # detected
    assert np.mean(cmds[-500:]) > 0.0  # and it keeps closing the gap rather than stopping


def test_data_collector_writes_documented_batches(tmp_path, bundle) -> None:
    env = ENVIRONMENTS["suburban-day-clear"]
    coll = DataCollector(1, 5000, ["veh-7"], [env.name], bundle.version)
    strat = RacconStrategy(bundle)
    res = simulate([Scenario(env, RAMP, 0)], strat, duration_s=5.0)
    assert res.metrics[0, lay.K_STEPS] == 500
    rt = OnboardRuntime.from_bundle(bundle, collector=coll).reset([env.name])
    obs = np.zeros((1, lay.N_O))
    obs[0, lay.O_GAP], obs[0, lay.O_VP], obs[0, lay.O_VE] = 12.0, 20.0, 20.0
    obs[0, lay.O_D_MAX] = env.d_max_mps2
    for k in range(300):
        obs[0, lay.O_T] = k * 0.01
        obs[0, lay.O_MSG_NEW] = 1.0 if k % 10 == 0 else 0.0
        # from 2 s on the messages report 20 m/s^2, beyond any road's friction
        obs[0, lay.O_V2V_A] = 20.0 if k >= 200 else 0.0
        rt.step(obs)
    paths = coll.flush(tmp_path)
    assert len(paths) == 1
    table = pq.read_table(paths[0])
    assert table.num_rows == 300
    assert table.column_names == list(COLUMNS)
    check = table.column("msg_check").to_numpy()
    assert not check[:200].any() and (check[200:] == 1).any()  # raccon.dc/4: the verdict
    lag = table.column("guard_lag_s").to_numpy()
    assert lag[-1] == np.float32(rt.lag_s_[0]) and 0.1 <= lag[-1] <= 0.9
    # where no guard runs (degrade-to-ACC, the paper's design) the column says 0
    for mode in ("degrade_acc", "raccon_paper"):
        other = DataCollector(1, 10, ["veh-8"], [env.name], bundle.version)
        rt2 = OnboardRuntime.from_bundle(bundle, mode=mode, collector=other).reset([env.name])
        for k in range(5):
            obs[0, lay.O_T] = k * 0.01
            rt2.step(obs)
        got = pq.read_table(other.flush(tmp_path / mode)[0]).column("guard_lag_s").to_numpy()
        assert (got == 0.0).all()
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    assert meta["raccon.vehicle_id"] == "veh-7"
    assert meta["raccon.schema_version"] == DATA_COLLECTOR_SCHEMA
    assert meta["raccon.model_version"] == bundle.version
    assert paths[0].stem == meta["raccon.batch_id"]
    assert not list(tmp_path.glob(".*.tmp"))


def test_bundle_mismatches_are_refused(tmp_path, bundle_dir) -> None:
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(bundle_dir, bad)
    meta = json.loads((bad / "bundle.json").read_text())
    meta["models"]["trusted"]["features"] = ["something_else"]
    (bad / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="trained on features"):
        load_bundle(bad)
    meta["models"]["trusted"]["features"] = list(
        load_bundle(bundle_dir).meta.models["trusted"].features)
    meta["schema_version"] = "raccon.bundle/0"
    (bad / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match="schema"):
        load_bundle(bad)
    shutil.rmtree(bad)
    shutil.copytree(bundle_dir, bad)
    (bad / "weights.npz").write_bytes(b"not a zip")
    with pytest.raises(BundleError, match="weights.npz"):
        load_bundle(bad)


def test_onboard_runtime_does_not_import_torch(bundle_dir) -> None:
    code = (
        "import sys, numpy as np\n"
        "from raccon.onboard.bundle import load_bundle\n"
        "from raccon.onboard.runtime import OnboardRuntime\n"
        "from raccon.world import layout as lay\n"
        f"b = load_bundle({str(bundle_dir)!r})\n"
        "rt = OnboardRuntime.from_bundle(b).reset(['highway-day-clear'])\n"
        "o = np.zeros((1, lay.N_O)); o[0, lay.O_D_MAX] = 7.9; o[0, lay.O_GAP] = 10\n"
        "rt.step(o)\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


def test_a_batch_of_the_wrong_shape_is_refused(bundle) -> None:
    rt = OnboardRuntime.from_bundle(bundle).reset(["highway-day-clear"])
    with pytest.raises(ValueError, match=r"obs: got shape \(4, "):
        rt.step(np.zeros((4, lay.N_O)))
    with pytest.raises(ValueError, match=r"got shape \(1, 5\)"):
        rt.step(np.zeros((1, 5)))


def test_an_invalid_first_reading_does_not_anchor_the_state(bundle) -> None:
    """A NaN own speed and radar gap on the very first step: once valid readings come, the
    vehicle follows normally (nothing was anchored at zero)."""
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle, lag_id=OPEN_LOOP).reset([env.name])
    rt.step(_row(0, 0.0, np.nan, 25.0, np.nan, 0.0, True, False, d))
    assert rt.out_["sensor_fault"][0] == 1.0
    for i in range(1, 400):
        cmd = rt.step(_row(i, 0.0, 14.75, 25.0, 25.0, 0.0, i % 4 == 0, False, d))
    assert rt.out_["sensor_fault"][0] == 0.0
    # the NaN, then 9 readings in doubt until 10 agreeing ones confirm the own speed
    assert rt.counters()["sensor_fault_steps"][0] == 10
    assert abs(rt.state_["gap_kf_m"][0] - 14.75) < 0.5 and abs(cmd[0]) < 0.5


def test_outliers_restart_the_filter_only_when_they_agree(bundle) -> None:
    """Three wild radar samples (200, 900, 2 m) are outliers; three that agree (a cut-in to
    7 m) are a new target."""
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    k = 0
    for _ in range(200):
        rt.step(_row(k, 0.0, 30.0, 25.0, 25.0, 0.0, k % 4 == 0, False, d))
        k += 1
    for gap in (200.0, 900.0, 2.0):
        for j in range(4):
            rt.step(_row(k, 0.0, gap, 25.0, 25.0, 0.0, j == 0, False, d))
            k += 1
    assert abs(rt.state_["gap_kf_m"][0] - 30.0) < 1.0  # none of them adopted
    for j in range(12):
        rt.step(_row(k, 0.0, 7.0, 25.0, 25.0, 0.0, j % 4 == 0, False, d))
        k += 1
    assert abs(rt.state_["gap_kf_m"][0] - 7.0) < 0.5  # the cut-in was


def test_dead_reckoning_never_makes_the_leader_reverse(bundle) -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    for i in range(200):
        rt.step(_row(i, 0.0, 14.75, 25.0, 25.0, 0.0, i % 4 == 0, False, d))
    for i in range(200, 900):  # radar blind for 7 s, fresh messages report full braking
        rt.step(_row(i, -d, np.nan, np.nan, 20.0, -2.0, False, False, d))
    assert rt.state_["speed_p_kf_mps"][0] >= 0.0
    assert rt.state_["accel_p_kf_mps2"][0] >= 0.0


class _NanPredictor:
    features = "trusted"
    target = "comp_accel"

    def predict(self, X: np.ndarray) -> np.ndarray:
        return np.full(len(X), np.nan)


def test_a_predictor_that_gives_no_number_raises_an_alarm(bundle) -> None:
    """Detection fails closed: a non-finite prediction cannot vouch for the message."""
    env = ENVIRONMENTS["highway-day-clear"]
    std = OnboardRuntime.from_bundle(bundle)
    rt = OnboardRuntime(_NanPredictor(), std.comparator, std.estimator, std.checker,
                        std.mitigator, std.sensors).reset([env.name])
    cmd = rt.step(_row(0, 0.0, 14.75, 25.0, 25.0, 0.0, True, False, env.d_max_mps2))
    assert rt.flag_[0] and rt.out_["mode"][0] == 1.0 and np.isfinite(cmd).all()
    with pytest.raises(ValueError, match="normalisation"):
        from raccon.onboard.mlp import MLP

        net = bundle.models["trusted"]
        MLP(net.weights, net.biases, net.x_mean, net.x_std * 0.0, net.y_mean, net.y_std)


def test_a_radar_that_stops_sending_is_stale_not_trusted(bundle) -> None:
    """A radar that keeps showing its last sample without new ones is a sensor fault after
    0.25 s; the filter then dead-reckons on the fresh messages of braking."""
    env = ENVIRONMENTS["city-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    for i in range(300):
        rt.step(_row(i, 0.0, 9.25, 15.0, 15.0, 0.0, i % 4 == 0, False, d))
    faults = []
    for i in range(300, 400):  # no new sample: the same reading, held; V2V reports braking
        rt.step(_row(i, -2.0, 9.25, 15.0, 15.0, 0.0, False, False, d))
        faults.append(rt.out_["sensor_fault"][0])
    assert faults[:20] == [0.0] * 20 and all(f == 1.0 for f in faults[30:])
    assert rt.state_["accel_p_kf_mps2"][0] == pytest.approx(-2.0)


class _Opaque:
    """The bundle's Predictor seen only through predict(): the runtime cannot compile it."""

    def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
        self.inner = inner
        self.features = inner.features
        self.target = inner.target

    def predict(self, X: np.ndarray) -> np.ndarray:
        return self.inner.predict(X)


@pytest.mark.parametrize("mode", ["raccon", "degrade_acc"])
def test_the_split_step_decides_like_the_fused_one(bundle, mode) -> None:
    """A Predictor called from Python between the two compiled halves gives the same drive."""
    def opaque(b, collector):  # type: ignore[no-untyped-def]
        std = OnboardRuntime.from_bundle(b, mode=mode, collector=collector)
        return OnboardRuntime(_Opaque(std.predictor), std.comparator, _Opaque(std.estimator),
                              std.checker, std.mitigator, std.sensors, collector)

    sc = [Scenario(e, a, 1) for e in parse_env_list("highway-day-windy,city-night-rainy")
          for a in (None, RAMP, JAM)]
    fused = RacconStrategy(bundle, mode=mode)
    split = RacconStrategy(bundle, mode=mode, make_runtime=opaque)
    r1 = simulate(sc, fused, duration_s=30.0)
    r2 = simulate(sc, split, duration_s=30.0)
    assert not split.runtime.fused_ and fused.runtime.fused_
    np.testing.assert_allclose(r1.metrics, r2.metrics, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(fused.flag_, split.flag_)


def test_a_collector_for_another_batch_is_refused(bundle) -> None:
    coll = DataCollector(3, 10, ["a", "b", "c"], ["highway-day-clear"] * 3, bundle.version)
    with pytest.raises(ValueError, match="records 3 vehicles"):
        OnboardRuntime.from_bundle(bundle, collector=coll).reset(["highway-day-clear"])


def test_the_stopping_guard_counts_the_acceleration_already_under_way(bundle) -> None:
    """No hostile input: 40 m behind a 16 m/s leader that brakes at 0.86 D_max at 1 s. The
    ego closes the gap at full throttle; the guard must brake in time although the actuator
    still accelerates (it collided when the guard took the command for the acceleration)."""
    from raccon.world.leader import LeaderTrajectory

    env = ENVIRONMENTS["suburban-night-clear"]
    dt, d = 0.01, env.d_max_mps2
    t = np.arange(1202) * dt
    a = np.where((t >= 1.0) & (t < 1.0 + 16.0 / (0.86 * d)), -0.86 * d, 0.0)
    v = np.maximum(0.0, 16.0 + np.cumsum(a) * dt)
    lead = LeaderTrajectory(dt, v, np.r_[np.diff(v) / dt, 0.0],
                            100 + np.r_[0.0, np.cumsum(v[:-1]) * dt], "test:stop")

    class FarBehind(RacconStrategy):
        def equilibrium_gap_m(self, speed_mps: float, d_max_mps2: float) -> float:
            return 40.0

    res = simulate([Scenario(env, None, 0, lead)], FarBehind(bundle, record=False),
                   duration_s=11.0)
    assert not res.metrics[0, lay.K_COLLIDED]


def test_a_plausible_but_false_first_own_speed_is_not_believed(bundle) -> None:
    """The own-speed sensor reads 0 on the first step while the ego drives at 29 m/s 17 m
    behind its leader (then intermittently 0 again): the first reading is used for its own
    step only; from the first disagreement on the vehicle does not accelerate until a run of
    agreeing readings confirms 29 m/s, and then it refuses the zeros."""
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    cmds = []
    for i in range(200):
        ve = 5e-324 if i == 0 or (i < 60 and i % 7 == 3) else 29.0
        cmds.append(rt.step(_row(i, 0.0, 17.0, 29.0, ve, 0.0, i % 10 == 0, False, d))[0])
    assert max(cmds[1:60]) <= 0.0  # in doubt: no acceleration
    assert rt.state_["speed_seen"][0] == 1.0 and rt.state_["speed_doubt"][0] == 0.0
    assert abs(rt.state_["in_speed_e_mps"][0] - 29.0) < 1e-9
    cmd = rt.step(_row(200, 0.0, 17.0, 29.0, 5e-324, 0.0, False, False, d))
    assert rt.out_["sensor_fault"][0] == 1.0  # a zero once confirmed: refused
    assert abs(rt.state_["in_speed_e_mps"][0] - 29.0) < 0.1 and cmd[0] < 1.0


def test_a_clean_start_is_unchanged_by_the_confirmation(bundle) -> None:
    """Agreeing readings from the first step: no doubt, no fault, and bit for bit the commands
    of an ego whose own speed had been confirmed before the drive began."""
    env = ENVIRONMENTS["highway-day-clear"]
    fresh = OnboardRuntime.from_bundle(bundle).reset([env.name])
    known = OnboardRuntime.from_bundle(bundle).reset([env.name])
    known.state_["speed_seen"] = 1.0  # confirmed long ago (the only difference)
    known.state_["speed_e_valid_mps"] = 25.0
    for i in range(300):
        obs = _row(i, 0.3 * np.sin(i / 30), 40.0 - 0.01 * i, 25.0, 25.0 + 0.01 * i, 1.0,
                   i % 10 == 0, False, env.d_max_mps2)
        a, b = fresh.step(obs), known.step(obs)
        assert a[0] == b[0], i
        assert fresh.out_["sensor_fault"][0] == 0.0 and fresh.state_["speed_doubt"][0] == 0.0
    assert fresh.state_["speed_seen"][0] == 1.0


def test_own_speed_is_believed_again_soon_after_a_long_fault(bundle) -> None:
    """Own speed and accelerometer both hostile for 3 s (the accelerometer reads 0 while the
    fault braking acts): the carried speed falls with the ego, so the true reading is believed
    again at once when the fault ends, not after the tolerance has grown for tens of seconds
    (the ego would brake, and stop, all that time)."""
    env = ENVIRONMENTS["city-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    v = 10.0
    for i in range(200):
        rt.step(_row(i, 0.0, 80.0, 10.0, v, 0.0, i % 10 == 0, False, d))
    faults, cmds = [], []
    for i in range(200, 1200):
        hostile = i < 500
        ve = (5e-324 if i % 2 else np.nan) if hostile else v
        ae = 5e-324 if hostile else 0.0
        cmd = rt.step(_row(i, 0.0, 80.0, 10.0, ve, ae, i % 10 == 0, False, d))[0]
        v = max(0.0, v + min(cmd, 0.0) * 0.01)  # the ego brakes as told (no lag here)
        faults.append(rt.out_["sensor_fault"][0])
        cmds.append(cmd)
    assert v < 7.0  # the fault braking acted
    assert all(f == 0.0 for f in faults[320:])  # believed again within 0.2 s of the end
    assert min(cmds[400:]) > -1.0  # and the fault braking stopped with it



def test_blind_dead_reckoning_back_dates_a_reported_braking(bundle) -> None:
    """Radar blind; P starts braking at -7 m/s^2 between two messages (10 Hz). The message
    that reports it arrives 0.05 s after the onset: the dead-reckoned speed must not stay
    above the truth (the braking is back-dated to the previous message's arrival)."""
    env = ENVIRONMENTS["highway-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])

    def step(i: int, v2v: float, gap: float, vp: float, radar: bool) -> None:
        obs = _row(i, v2v, gap, vp, 25.0, 0.0, radar, False, d)
        obs[0, lay.O_MSG_NEW] = float(i % 10 == 0)
        rt.step(obs)

    for i in range(300):
        step(i, 0.0, 14.75, 25.0, i % 10 == 0)
    truth = 25.0
    for i in range(300, 320):
        a = -7.0 if i >= 305 else 0.0
        truth += a * 0.01
        step(i, -7.0 if i >= 310 else 0.0, np.nan, np.nan, True)
        if i == 310:
            vp_kf = rt.state_["speed_p_kf_mps"][0]
            assert truth - 0.75 <= vp_kf <= truth  # never optimistic, at most 0.1 s early
            assert rt.state_["accel_p_kf_mps2"][0] == -7.0


def test_a_reading_below_the_radars_minimum_range_is_no_target(bundle) -> None:
    """Five radar samples of a stopped object at 5e-324 m (below any radar's minimum range):
    refused as a sensor fault, not taken for a cut-in that would stop the ego."""
    env = ENVIRONMENTS["suburban-night-rainy"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    for i in range(300):
        rt.step(_row(i, 0.0, 40.0, 14.0, 14.0, 0.0, i % 10 == 0, False, d))
    cmds = [rt.step(_row(i, 0.0, 5e-324, 0.0, 14.0, 0.0, i % 10 == 0, False, d))[0]
            for i in range(300, 350)]
    assert rt.out_["sensor_fault"][0] == 1.0
    assert abs(rt.state_["gap_kf_m"][0] - 40.0) < 1.0  # the filter only predicted
    assert min(cmds) > -2.5  # no emergency braking for a phantom


def test_an_intermittent_zero_cannot_drag_a_slow_ego_to_a_standstill(bundle) -> None:
    """Driving off from 0.3 m/s at +2 m/s^2 while two own-speed readings in three are 0 and
    the accelerometer then reads 0 too (a slow ego is within the 1 m/s jump tolerance of 0):
    a fall of more than 0.25 m/s in one step is no reading, so the believed speed follows
    the truth instead of locking at 0 once the truth has left the tolerance."""
    env = ENVIRONMENTS["city-day-clear"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    v = 0.3
    for i in range(400):
        v += 2.0 * 0.01
        honest = i < 20 or i % 3 == 0
        rt.step(_row(i, 0.0, 60.0, 10.0, v if honest else 5e-324, 2.0 if honest else 5e-324,
                     i % 10 == 0, False, d))
    assert abs(rt.state_["in_speed_e_mps"][0] - v) < 0.1  # 8.3 m/s believed, not ~0


def test_radar_and_own_speed_both_in_fault_brake_at_the_limit(bundle) -> None:
    """The radar and the own speed both give nothing valid: every input of the guard is a
    guess, so the ego brakes at the road's limit (one of the two alone: the milder fault
    braking, after 0.5 s)."""
    env = ENVIRONMENTS["city-day-snowy"]
    d = env.d_max_mps2
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    for i in range(300):
        rt.step(_row(i, 0.0, 20.0, 6.0, 6.0, 0.0, i % 10 == 0, False, d))
    only_radar = [rt.step(_row(i, 0.0, np.nan, np.nan, 6.0, 0.0, True, False, d))[0]
                  for i in range(300, 310)]
    assert min(only_radar) > -d + 0.5
    for i in range(310, 400):
        rt.step(_row(i, 0.0, 20.0, 6.0, 6.0, 0.0, i % 10 == 0, False, d))
    both = [rt.step(_row(i, 0.0, np.nan, np.nan, np.nan, 0.0, True, False, d))[0]
            for i in range(400, 410)]
    assert both[0] > -d + 0.5  # one step of both: not yet
    assert all(c == -d for c in both[5:])


@pytest.mark.parametrize("mode", ["raccon", "degrade_acc"])
def test_long_sensor_faults_compiled_and_oracle_agree(bundle, mode) -> None:
    """Long drives (30 s, 16 rows) of scheduled faults, so that the slow paths run too: radar
    blackouts of up to 3 s during hard braking reported by messages at jittered intervals
    (back-dated dead reckoning), own-speed and accelerometer faults longer than the fault
    braking's reaction (the carried speed's cap), zeros within the jump tolerance, readings
    below the radar's minimum range, and both sensors out at once."""
    env = ENVIRONMENTS["suburban-day-clear"]
    d = env.d_max_mps2
    B, n = 16, 3000
    rng = np.random.default_rng(7)
    rt = OnboardRuntime.from_bundle(bundle, mode=mode).reset([env.name] * B)
    ref = ReferenceStep(rt)
    gap, vp, ve = np.full(B, 30.0), np.full(B, 20.0), np.full(B, 20.0)
    ap = np.zeros(B)
    radar_out = np.zeros(B, int)
    own_out = np.zeros(B, int)
    next_msg = rng.integers(0, 10, B)
    held = np.zeros(B)
    paths = {"cap": 0, "onset": 0}
    for i in range(n):
        ap = np.where(rng.random(B) < 0.01, rng.uniform(-0.9 * d, 1.5, B), ap)
        ap = np.where(vp <= 0.0, np.maximum(ap, 0.0), ap)
        radar_out = np.where((radar_out == 0) & (rng.random(B) < 0.003),
                             rng.integers(5, 300, B), np.maximum(radar_out - 1, 0))
        own_out = np.where((own_out == 0) & (rng.random(B) < 0.002),
                           rng.integers(5, 300, B), np.maximum(own_out - 1, 0))
        new_msg = next_msg <= i
        held = np.where(new_msg, ap, held)
        next_msg = np.where(new_msg, i + rng.integers(7, 14, B), next_msg)
        obs = np.zeros((B, lay.N_O))
        obs[:, lay.O_T] = i * 0.01
        obs[:, lay.O_V2V_A] = held
        obs[:, lay.O_MSG_NEW] = new_msg
        obs[:, lay.O_ALIVE] = 1.0
        obs[:, lay.O_D_MAX] = d
        sample = (i % 4 == 0) | (radar_out > 0)
        obs[:, lay.O_RADAR_NEW] = sample
        kind = rng.integers(0, 3, B)
        obs[:, lay.O_GAP] = np.where(radar_out > 0, np.where(kind == 0, np.nan, np.where(
            kind == 1, 5e-324, -3.0)), gap + rng.normal(0, 0.05, B))
        obs[:, lay.O_VP] = np.where(radar_out > 0, np.nan, vp)
        obs[:, lay.O_VE] = np.where(own_out > 0, np.where(kind == 0, np.nan, 5e-324),
                                    ve + rng.normal(0, 0.02, B))
        obs[:, lay.O_AE] = np.where(own_out > 0, 5e-324, 0.0)
        cmd = rt.step(obs)
        want = ref.step(obs)
        np.testing.assert_allclose(cmd, want["cmd"], rtol=1e-9, atol=1e-9, err_msg=str(i))
        ref.applied(cmd)
        np.testing.assert_array_equal(rt.out_["sensor_fault"] > 0.5, want["fault"],
                                      err_msg=str(i))
        np.testing.assert_array_equal(rt.out_["msg_check"], want["msg_check"], err_msg=str(i))
        np.testing.assert_array_equal(rt.flag_, want["flag"], err_msg=str(i))
        np.testing.assert_allclose(rt.state_["speed_p_kf_mps"], ref.x[:, 1], rtol=1e-9,
                                   atol=1e-9, err_msg=str(i))
        paths["cap"] += int((rt.state_["own_fault_s"] >= 0.6).sum())
        paths["onset"] += int(((radar_out > 0) & new_msg & (held < -1.0)).sum())
        # the world: both follow their commands (no lag), P at ap
        vp = np.maximum(vp + ap * 0.01, 0.0)
        ve = np.maximum(ve + np.clip(cmd, -d, 2.5) * 0.01, 0.0)
        gap = np.maximum(gap + (vp - ve) * 0.01, 0.5)
    assert paths["cap"] > 100 and paths["onset"] > 5  # the slow paths did run


def test_after_the_warm_up_a_runtime_compiles_nothing_more(tmp_path) -> None:
    """``warm_kernels`` gives the step the types the runtime passes: in a fresh interpreter,
    a RACCON drive after it adds no compiled signature (else each worker would compile its
    own after all). The training replay has one signature whatever optional inputs a caller
    gives (a read-only broadcast or a new array)."""
    script = f"""
from pathlib import Path
import numpy as np
from raccon.onboard.runtime import warm_kernels
from raccon.onboard import features, kernel as K
warm_kernels()
assert len(K.onboard_step.signatures) == 1
from tests.onboard.conftest import write_bundle
from raccon.onboard.strategy import RacconStrategy
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import Scenario, simulate
bundle = write_bundle(Path({str(tmp_path)!r}) / "m")
simulate([Scenario(ENVIRONMENTS["highway-day-clear"])], RacconStrategy(bundle), None, 2.0)
assert len(K.onboard_step.signatures) == 1, K.onboard_step.signatures
from raccon.onboard.filters import filter_gains
g = filter_gains(0.01, 10.0, 50.0, np.array([0.1, 0.2]), np.array([0.05, 0.05]), 0.5)
z = np.zeros((30, 2))
features.replay_features(g, 0.01, z + 20.0, z + 25.0, z + 25.0, z, z, z == 0.0, fast=z,
                         no_comm=z > 1.0, radar_fault=z > 1.0, d_max_mps2=np.full(2, 8.0))
features.replay_features(g.tolist(), 0.01, z + 20.0, 25.0, z + 25.0, z, z, True)
assert len(features._replay.signatures) == 1, features._replay.signatures
print("ok")
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
