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

    def act(self, obs: np.ndarray) -> np.ndarray:
        cmd = super().act(obs)
        ref = self.ref.step(obs)
        alive = obs[:, lay.O_ALIVE] > 0.5
        np.testing.assert_allclose(cmd[alive], ref["cmd"][alive], rtol=1e-9, atol=1e-9)
        np.testing.assert_array_equal(self.runtime.flag_[alive], ref["flag"][alive])
        np.testing.assert_array_equal(self.runtime.out_["mode"][alive], ref["mode"][alive])
        np.testing.assert_array_equal(self.runtime.out_["choice"][alive], ref["choice"][alive])
        self.steps_compared += 1
        return cmd


@pytest.mark.parametrize("mode", ["raccon", "degrade_acc"])
@pytest.mark.parametrize("predictor", ["trusted", "paper"])
def test_compiled_step_decides_like_the_numpy_oracle(bundle, mode, predictor) -> None:
    sc = [Scenario(e, a, 1) for e in parse_env_list("highway-day-windy,city-night-rainy")
          for a in (None, RAMP, JAM)]
    strat = _Twin(bundle, predictor=predictor, mode=mode)
    res = simulate(sc, strat, duration_s=40.0)
    assert strat.steps_compared == 4000
    assert res.strategy_results["runs"][0]["model_version"] == bundle.version
    if mode == "raccon":  # the attacks were met: mitigation ran, so its branch was compared
        assert strat.runtime.counters()["mitigation_steps"].max() > 100


finite_or_not = st.one_of(st.floats(-1e6, 1e6), st.just(np.nan), st.just(np.inf),
                          st.just(-np.inf), st.just(1e308), st.just(-1e308), st.just(5e-324))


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
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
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
    """A fresh message reporting -1e6 m/s^2 with the leader far ahead: bounded trust."""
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
        rt.step(obs)
    paths = coll.flush(tmp_path)
    assert len(paths) == 1
    table = pq.read_table(paths[0])
    assert table.num_rows == 300
    assert table.column_names == list(COLUMNS)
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
    rt = OnboardRuntime.from_bundle(bundle).reset([env.name])
    rt.step(_row(0, 0.0, np.nan, 25.0, np.nan, 0.0, True, False, d))
    assert rt.out_["sensor_fault"][0] == 1.0
    for i in range(1, 400):
        cmd = rt.step(_row(i, 0.0, 14.75, 25.0, 25.0, 0.0, i % 4 == 0, False, d))
    assert rt.out_["sensor_fault"][0] == 0.0
    assert rt.counters()["sensor_fault_steps"][0] == 1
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
