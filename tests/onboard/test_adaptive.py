"""Thresholds that adapt to what the trusted sensors see: the noise ratio, the manoeuvre
allowance, and that training calibrates exactly what the vehicle compares."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from raccon.onboard.bundle import BundleError, load_bundle, save_bundle
from raccon.onboard.comparator import Adaptive, Comparator, adapted_residual, allowance_of
from raccon.onboard.features import (
    HISTORY_JERK_STEPS,
    NOISE_NIS_CLIP,
    NOISE_SAMPLE_MAX_S,
    NOISE_SETTLE_S,
    NOISE_TAU_S,
    replay_features,
)
from raccon.onboard.lag_id import LagIdentifier
from raccon.onboard.runtime import OnboardRuntime
from raccon.onboard.strategy import RacconStrategy
from raccon.world.config import WorldConfig, WorldVariant
from raccon.world.control import K_A
from raccon.world.environments import ENVIRONMENTS, parse_env_list
from raccon.world.simulation import Scenario, simulate
from tests.onboard.conftest import bundle_meta, bundle_models
from tests.onboard.test_runtime import JAM, RAMP, _row, _Twin

ENV = "highway-day-clear"


def adaptive_meta(reference: float = 0.5, jerk_lag_s: float = 0.25,
                  thr: float = 0.8, jerk_reference: float = 0.05) -> dict:
    meta = bundle_meta(thr)
    meta["thresholds"]["adaptive"] = {"trusted": {
        "tau_s": NOISE_TAU_S, "nis_clip": NOISE_NIS_CLIP, "settle_s": NOISE_SETTLE_S,
        "sample_max_s": NOISE_SAMPLE_MAX_S, "jerk_steps": HISTORY_JERK_STEPS, "max_scale": 4.0,
        "reference": {e: reference for e in ENVIRONMENTS}, "jerk_lag_s": jerk_lag_s,
        "jerk_reference": {e: jerk_reference for e in ENVIRONMENTS}, "jerk_reference_pct": 99.0,
        "allowance_max_mps2": 1.0}}
    return meta


@pytest.fixture(scope="module")
def adaptive_bundle(tmp_path_factory: pytest.TempPathFactory):
    """Low thresholds (the Comparator flags often), a reference below the measured noise
    ratio (a scale above 1) and a jerk allowance."""
    return load_bundle(save_bundle(tmp_path_factory.mktemp("adaptive") / "m",
                                   adaptive_meta(thr=0.15), bundle_models()))


class _Counted(_Twin):
    """The oracle twin, counting the steps whose anomaly the fixed rule would judge
    otherwise (``|residual| > threshold``)."""

    def start(self, context) -> None:  # type: ignore[no-untyped-def]
        super().start(context)
        self.differs = self.exceeded = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        before = self.runtime.state_["run"].copy()
        cmd = super().act(obs)
        rt = self.runtime
        counted = rt.state_["run"] > before  # the step's residual was above its limit
        fixed = np.abs(rt.out_["comp_mps2"] - rt.out_["pred_mps2"]) > rt.threshold_
        self.differs += int((counted != fixed).sum())
        self.exceeded += int(counted.sum())
        return cmd


class _Ratio(RacconStrategy):
    """RACCON that tells each row's noise ratio at the end."""

    def ratio(self) -> np.ndarray:
        return np.sqrt(self.runtime.state_["noise_nis"])


def test_the_compiled_step_adapts_its_thresholds_like_the_numpy_oracle(adaptive_bundle
                                                                       ) -> None:
    """With a reference below the measured ratio (scale above 1) and a jerk allowance, in a
    world twice as noisy, both implementations flag and decide alike at every step."""
    world = WorldVariant(name="noisy", noise_factor=2.0).apply(WorldConfig())
    sc = [Scenario(e, a, 1) for e in parse_env_list("highway-day-windy,city-night-rainy")
          for a in (None, RAMP, JAM)]
    strat = _Counted(adaptive_bundle)
    simulate(sc, strat, world, duration_s=40.0)
    assert strat.steps_compared == 4000
    assert (strat.runtime.noise_scale_ > 1.5).all()  # the scale really entered the step
    # both outcomes met, and the adapted rule decided steps the fixed one would not
    assert strat.exceeded > 100 and strat.differs > 100
    assert strat.runtime.config_["jerk_gain"][0] == pytest.approx(
        K_A * 0.25 / (HISTORY_JERK_STEPS * 0.01))


def test_the_noise_ratio_measures_how_noisy_the_radar_is(bundle) -> None:
    """Benign drives: the ratio is near 1 where the radar is as its datasheet says, and
    about 1.5 to 2 times that with every sensor twice as noisy (the innovations also hold the
    leader's manoeuvres, which do not double)."""
    ratios = {}
    for factor in (1.0, 2.0):
        world = WorldVariant(name=f"x{factor}", noise_factor=factor).apply(WorldConfig())
        strat = _Ratio(bundle)
        simulate([Scenario(ENVIRONMENTS[ENV], None, s) for s in (1, 2, 3)], strat, world,
                 duration_s=120.0)
        ratios[factor] = strat.ratio()
    assert ((ratios[1.0] > 0.7) & (ratios[1.0] < 1.3)).all(), ratios
    quotient = ratios[2.0] / ratios[1.0]
    assert ((quotient > 1.3) & (quotient < 2.2)).all(), quotient


def _stream(n: int, seed: int, noise: float = 0.1) -> dict[str, np.ndarray]:
    """Sensor rows of a preceding car that brakes and accelerates, an ego at the CACC gap
    behind it (radar every 4 steps, white noise of ``noise`` on gap and speed)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    a_p = 1.0 * np.sin(0.4 * t) + 0.8 * np.sign(np.sin(1.3 * t))
    v_p = 20.0 + np.cumsum(a_p) * 0.01
    v_e = v_p.copy()  # the ego holds the CACC gap: COMP is not saturated
    gap = 1.0 + 0.55 * v_e
    return {"gap": gap + rng.normal(0, noise, n), "vp": v_p + rng.normal(0, noise, n),
            "ve": v_e, "ae": np.zeros(n), "v2v": a_p + rng.normal(0, 0.3, n),
            "radar_new": (np.arange(n) % 4) == 0}


def test_training_calibrates_what_the_vehicle_compares(tmp_path: Path) -> None:
    """The noise ratio the training replay computes is the vehicle's, step for step, and a
    step exceeds the adapted threshold on board exactly when the training-side adapted
    residual (:func:`adapted_residual`) exceeds the calibrated threshold."""
    env = ENVIRONMENTS[ENV]
    # a radar twice as noisy as the filter assumes (ratio about 2.8), a reference of 2: the
    # scale is neither 1 nor its largest (4)
    adaptive_bundle = load_bundle(save_bundle(tmp_path / "m",
                                              adaptive_meta(thr=0.1, reference=2.0),
                                              bundle_models()))
    rt = OnboardRuntime.from_bundle(adaptive_bundle,
                                    lag_id=LagIdentifier(enabled=False)).reset([ENV])
    x = _stream(3000, 3)
    n = len(x["gap"])
    nis, fast, signed, exceed = (np.empty(n) for _ in range(4))
    prev_run = 0.0
    for i in range(n):
        fast[i] = rt.state_["fast"][0]
        rt.step(_row(i, x["v2v"][i], x["gap"][i], x["vp"][i], x["ve"][i], x["ae"][i],
                     bool(x["radar_new"][i]), False, env.d_max_mps2))
        nis[i] = rt.state_["noise_nis"][0]
        signed[i] = rt.out_["comp_mps2"][0] - rt.out_["pred_mps2"][0]
        run = rt.state_["run"][0]
        exceed[i] = run > prev_run  # the Comparator counted this step as above its limit
        prev_run = run
    sen = rt.sensors
    rep = replay_features(
        rt.gains_, sen.dt_s, x["gap"][:, None], x["vp"][:, None], x["ve"][:, None],
        x["ae"][:, None], x["v2v"][:, None], x["radar_new"][:, None], fast[:, None],
        d_max_mps2=env.d_max_mps2)
    np.testing.assert_array_equal(rep.noise_nis[:, 0], nis)
    comp = adaptive_bundle.comparator("trusted")
    change = np.where(rep.settled[:, 0], rep.trusted[:, 0, 2] - rep.trusted[:, 0, 3], 0.0)
    assert not rep.settled[:290, 0].any() and rep.settled[310:, 0].all()
    scale = np.sqrt(nis[310:]) / 2.0
    assert ((scale > 1.05) & (scale < 3.9)).mean() > 0.9
    seen = comp.compared_residual(ENV, signed, nis, change, sen.dt_s)
    assert 0.02 < exceed.mean() < 0.98  # both outcomes met
    np.testing.assert_array_equal(seen > comp.thresholds_[ENV], exceed.astype(bool))


def test_adapted_residual_and_its_bounds() -> None:
    """The scale within 1 and its maximum; the allowance beyond the jerk reference, capped,
    and only for a residual of the change's sign (a message hiding P's braking onset reports
    more than the prediction while P's acceleration falls: no allowance)."""
    a = Adaptive({"e": 2.0}, max_scale=3.0, jerk_lag_s=0.25, jerk_reference={"e": 0.05},
                 allowance_max_mps2=0.5)
    gain = a.jerk_gain(0.01)
    assert gain == pytest.approx(K_A * 0.25 / 0.1)
    nis = np.array([0.0, 4.0, 16.0, 100.0, 4.0, 4.0, 4.0])  # ratios 0, 1, 2, 5, 1, 1, 1 of 2
    change = np.array([0.0, -0.25, 0.0, 0.0, -0.04, 0.25, 5.0])
    resid = np.array([1.0, -1.0, 1.0, 1.0, 1.0, -1.0, 1.0])
    got = adapted_residual(resid, nis, change, 2.0, 3.0, gain, 0.05, 0.5)
    np.testing.assert_allclose(got, [1.0, 1.0 - gain * 0.2, 0.5, 1.0 / 3.0, 1.0, 1.0, 0.5])
    # the compiled allowance agrees, row by row
    for r, ch, want in zip(resid, change, 1.0 - np.array(got) * [1, 1, 2, 3, 1, 1, 1],
                           strict=True):
        assert allowance_of(r, ch, 0.05, gain, 0.5) == pytest.approx(want, abs=1e-12)
    for bad in ({"max_scale": 0.5}, {"jerk_lag_s": -1.0}, {"reference": {"e": 0.0}},
                {"jerk_reference": {"e": -0.1}}, {"allowance_max_mps2": np.nan},
                {"jerk_reference_pct": 101.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Adaptive(**{"reference": {"e": 1.0}, **bad})
    with pytest.raises(ValueError, match="reference: nothing for environment"):
        Comparator.from_thresholds({"e": 0.3, "f": 0.3}, 3, Adaptive({"e": 1.0}))


def test_fitting_adaptive_thresholds_fills_the_references() -> None:
    """The references are the median noise ratio and the 99th percentile of the change of
    P's filtered acceleration; the thresholds are the fixed ones (they only widen beyond)."""
    rng = np.random.default_rng(0)
    n = 20_000
    resid = np.abs(rng.normal(0, 0.1, n))
    nis = np.where(np.arange(n) < n // 2, 1.0, 4.0)  # half the drive twice as noisy
    change = rng.normal(0, 0.1, n)
    seq = np.repeat(np.arange(1, n // 10 + 1), 10)
    fit = Comparator(persistence_steps=1).fit(
        {"e": resid}, {"e": seq}, adaptive=Adaptive(max_scale=4.0, jerk_lag_s=0.25),
        noise_nis={"e": nis}, accel_change={"e": change})
    fixed = Comparator(persistence_steps=1).fit({"e": resid}, {"e": seq})
    a = fit.adaptive_
    assert a.reference["e"] == pytest.approx(1.5)  # the median of 1 and 2
    assert a.jerk_reference["e"] == pytest.approx(np.percentile(np.abs(change), 99))
    assert (a.max_scale, a.jerk_lag_s) == (4.0, 0.25)
    assert fit.thresholds_ == fixed.thresholds_
    with pytest.raises(ValueError, match="need noise_nis"):
        Comparator().fit({"e": resid}, {"e": seq}, adaptive=Adaptive())


def test_a_bundle_whose_noise_ratio_differs_from_the_runtimes_is_refused(tmp_path: Path
                                                                         ) -> None:
    meta = adaptive_meta()
    meta["thresholds"]["adaptive"]["trusted"]["tau_s"] = 10.0
    with pytest.raises(BundleError, match="tau_s") as err:
        save_bundle(tmp_path / "m", meta, bundle_models())
    assert "10" in str(err.value)
    path = save_bundle(tmp_path / "ok", adaptive_meta(), bundle_models())
    raw = json.loads((path / "bundle.json").read_text())
    raw["thresholds"]["adaptive"]["trusted"]["max_scale"] = 0.5
    (path / "bundle.json").write_text(json.dumps(raw))
    with pytest.raises(BundleError, match="max_scale"):
        load_bundle(path)


def test_fixed_thresholds_when_the_bundle_says_nothing(tmp_path: Path) -> None:
    """A bundle without ``adaptive`` (every bundle before v2's adaptation) runs as before:
    a step counts as anomalous exactly when ``|residual| > threshold``, in a world twice as
    noisy behind a manoeuvring leader."""
    b = load_bundle(save_bundle(tmp_path / "m", bundle_meta(0.15), bundle_models()))
    assert b.adaptive("trusted") is None
    env = ENVIRONMENTS[ENV]
    rt = OnboardRuntime.from_bundle(b, lag_id=LagIdentifier(enabled=False)).reset([ENV])
    x = _stream(2000, 5)
    counted = fixed = 0
    for i in range(2000):
        before = rt.state_["run"][0]
        rt.step(_row(i, x["v2v"][i], x["gap"][i], x["vp"][i], x["ve"][i], x["ae"][i],
                     bool(x["radar_new"][i]), False, env.d_max_mps2))
        above = rt.residual_[0] > rt.threshold_[0]
        assert (rt.state_["run"][0] > before) == above
        counted += int(above)
        fixed += 1
    assert 0 < counted < fixed


def test_the_noise_ratio_holds_through_radar_outages_and_a_new_target() -> None:
    """Radar outages (10 s, then half a second every 5 s) while messages report a braking
    that is not there and steer the dead reckoning, then a cut-in: the samples after each,
    far from the dead-reckoned state, are not taken for noise (without the settle time the
    short outages raise the ratio by about 60 %)."""
    from raccon.onboard.filters import filter_gains
    from raccon.world.config import SensorConfig

    sen = SensorConfig()
    gains = filter_gains(0.01, sen.radar_hz, sen.radar_max_hz, np.array([0.05]),
                         np.array([0.05]), 0.5)
    x = _stream(16000, 2, noise=0.05)
    fault = np.zeros(16000, bool)
    fault[3000:4000] = True  # 10 s without a valid radar reading
    for t0 in range(7000, 14000, 500):
        fault[t0:t0 + 50] = True  # then half a second every 5 s
    gap = x["gap"].copy()
    gap[14500:] += 15.0  # a new target, 15 m further
    v2v = np.where(fault, -3.0, x["v2v"])  # the messages report braking meanwhile
    rep = replay_features(gains, 0.01, gap[:, None], x["vp"][:, None], x["ve"][:, None],
                          x["ae"][:, None], v2v[:, None], x["radar_new"][:, None],
                          radar_fault=fault[:, None])
    ratio = np.sqrt(rep.noise_nis[:, 0])
    before = ratio[2999]
    assert np.abs(ratio[3000:] / before - 1.0).max() < 0.1
    assert not rep.settled[3000:4290, 0].any() and not rep.settled[14500:14550, 0].any()
    with pytest.raises(ValueError, match="gains: got shape"):
        replay_features(gains[:, :12], 0.01, gap[:, None], x["vp"][:, None], x["ve"][:, None],
                        x["ae"][:, None], v2v[:, None], x["radar_new"][:, None])


def test_a_bundle_whose_adaptation_misses_an_environment_is_refused(tmp_path: Path) -> None:
    meta = adaptive_meta()
    meta["thresholds"]["adaptive"]["trusted"]["jerk_reference"] = {ENV: 0.1}
    with pytest.raises(BundleError, match=r"thresholds\.adaptive\.trusted\.jerk_reference"
                                          r".*no value for environment\(s\)"):
        save_bundle(tmp_path / "m", meta, bundle_models())
