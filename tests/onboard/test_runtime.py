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
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.simulation import Scenario, simulate

RAMP = AttackSpec(name="ramp", operation="mutation", frequency="continuous", start_s=10,
                  bias={"kind": "linear", "b": 0.3}, mechanism="mitm")
JAM = AttackSpec(name="jam", operation="delivery_prevention", frequency="cluster", start_s=5,
                 period_s=10, duration_s=3, mechanism="jamming")


@pytest.mark.parametrize("mode", ["raccon", "degrade_acc"])
@pytest.mark.parametrize("predictor", ["trusted", "paper"])
def test_compiled_step_decides_like_the_numpy_reference(bundle, mode, predictor,
                                                        monkeypatch) -> None:
    sc = [Scenario(e, a, 1) for e in parse_env_list("highway-day-windy,city-night-rainy")
          for a in (None, RAMP, JAM)]
    results = {}
    orig = OnboardRuntime.__init__
    for compiled in (True, False):
        def init(self, *a, _c=compiled, **k):  # type: ignore[no-untyped-def]
            k["compiled"] = _c
            orig(self, *a, **k)

        monkeypatch.setattr(OnboardRuntime, "__init__", init)
        strat = RacconStrategy(bundle, predictor=predictor, mode=mode)
        res = simulate(sc, strat, duration_s=40.0)
        results[compiled] = (res.metrics, strat.flag_.copy(), strat.no_comm_.copy())
    np.testing.assert_allclose(results[True][0], results[False][0], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(results[True][1], results[False][1])
    np.testing.assert_array_equal(results[True][2], results[False][2])


finite_or_not = st.one_of(st.floats(-1e6, 1e6), st.just(np.nan), st.just(np.inf),
                          st.just(-np.inf))


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(st.tuples(finite_or_not, finite_or_not, finite_or_not, finite_or_not,
                               finite_or_not, st.booleans(), st.booleans()),
                     min_size=1, max_size=30))
def test_malformed_inputs_never_give_a_nonfinite_or_out_of_limit_command(bundle, rows) -> None:
    env = ENVIRONMENTS["highway-day-clear"]
    for compiled in (True, False):
        rt = OnboardRuntime(bundle, [env.name], WorldConfig(), compiled=compiled)
        for i, (v2v, gap, vp, ve, ae, radar_new, no_comm) in enumerate(rows):
            obs = np.zeros((1, lay.N_O))
            obs[0, lay.O_T] = i * 0.01
            obs[0, lay.O_V2V_A], obs[0, lay.O_GAP], obs[0, lay.O_VP] = v2v, gap, vp
            obs[0, lay.O_VE], obs[0, lay.O_AE] = ve, ae
            obs[0, lay.O_D_MAX] = env.d_max_mps2
            obs[0, lay.O_RADAR_NEW] = float(radar_new)
            obs[0, lay.O_NO_COMM] = float(no_comm)
            obs[0, lay.O_MSG_NEW] = 1.0
            cmd = rt.step(obs)
            assert np.isfinite(cmd).all()
            assert -env.d_max_mps2 - 1e-9 <= cmd[0] <= 2.5 + 1e-9


def test_data_collector_writes_documented_batches(tmp_path, bundle) -> None:
    env = ENVIRONMENTS["suburban-day-clear"]
    coll = DataCollector(1, 5000, ["veh-7"], [env.name], bundle.version)
    strat = RacconStrategy(bundle)
    res = simulate([Scenario(env, RAMP, 0)], strat, duration_s=5.0)
    assert res.metrics[0, lay.K_STEPS] == 500
    rt = OnboardRuntime(bundle, [env.name], WorldConfig(), collector=coll)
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
    meta["models"]["trusted"]["features"] = list(load_bundle(bundle_dir).meta["models"][
        "trusted"]["features"])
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
        "from raccon.world.config import WorldConfig\n"
        "from raccon.world import layout as lay\n"
        f"b = load_bundle({str(bundle_dir)!r})\n"
        "rt = OnboardRuntime(b, ['highway-day-clear'], WorldConfig())\n"
        "o = np.zeros((1, lay.N_O)); o[0, lay.O_D_MAX] = 7.9; o[0, lay.O_GAP] = 10\n"
        "rt.step(o)\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
