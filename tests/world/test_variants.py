"""World variants (the generalization suite's worlds) and the ACM's feed-forward mismatch."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.attacks.spec import CampaignError, builtin_campaign, parse_campaign
from raccon.world import engine
from raccon.world.config import NOISE_FIELDS, VehicleConfig, WorldConfig, WorldVariant
from raccon.world.kernel_constants import AIR_DENSITY, GRAVITY

V, M, CDA, CRR, P, DRIVE, D = 25.0, 1500.0, 0.66, 0.01, 100_000.0, 3.5, 8.0


def _acm(a_des: float, mass: float, mass_ff: float, cda: float, cda_ff: float) -> float:
    """One ACM step without lag (alpha 1): the acceleration the forces give at once."""
    return engine.acm_accel(V, a_des, 0.0, 0.0, mass, 1.0 / mass, cda, CRR, P, DRIVE, D,
                             1.0, 1.0, mass_ff, cda_ff)[0]


def test_a_load_the_controller_does_not_know_scales_the_response() -> None:
    """The feed-forward asks for m_ff a + F_res(m_ff, cda_ff); the true car gets (that -
    F_res(m, cda)) / m: a gain m_ff / m and an offset. With no mismatch: exactly a_des."""
    f_res = lambda m, c: 0.5 * AIR_DENSITY * c * V * V + CRR * m * GRAVITY  # noqa: E731
    assert _acm(1.0, M, M, CDA, CDA) == pytest.approx(1.0, abs=1e-12)
    heavy = _acm(1.0, 1.2 * M, M, CDA, CDA)
    assert heavy == pytest.approx((M * 1.0 + f_res(M, CDA) - f_res(1.2 * M, CDA)) / (1.2 * M))
    assert heavy < 0.85
    draggy = _acm(0.0, M, M, 1.2 * CDA, CDA)  # a roof box: cruising decelerates
    assert draggy == pytest.approx((f_res(M, CDA) - f_res(M, 1.2 * CDA)) / M)
    assert draggy < -0.03  # 0.2 x 0.66 m^2 more drag at 25 m/s


def test_default_controller_model_is_the_true_one() -> None:
    v = VehicleConfig(mass_kg=1800)
    assert v.controller_mass == 1800 and v.controller_cda == v.cda_m2
    assert VehicleConfig(mass_kg=1800, controller_mass_kg=1500).controller_mass == 1500


def test_a_variant_overrides_fields_and_scales_every_noise() -> None:
    base = WorldConfig().with_lag(0.4)
    w = WorldVariant(name="heavy-noisy", noise_factor=2.0,
                     vehicle={"mass_kg": 1800, "controller_mass_kg": 1500},
                     sensors={"gap_offset_m": 0.5}).apply(base)
    assert w.vehicle.lag_s == 0.4 and w.vehicle.mass_kg == 1800  # the base stays
    assert w.sensors.gap_offset_m == 0.5
    for f in NOISE_FIELDS:
        assert getattr(w.sensors, f) == pytest.approx(2 * getattr(base.sensors, f))


@pytest.mark.parametrize(("spec", "needle"), [
    ({"name": "x", "vehicle": {"lag_s": 0.9}}, "vehicle.lag_s: got 0.9"),
    ({"name": "x", "vehicle": {"mas_kg": 1.0}}, "unknown field(s) ['mas_kg']"),
    ({"name": "x", "noise_factor": -1}, "noise_factor: got -1"),
    ({"name": "no spaces"}, "name: got 'no spaces'"),
])
def test_a_bad_variant_is_refused_with_its_field(spec, needle) -> None:
    camp = {"attacks": [{"name": "j", "operation": "delivery_prevention",
                         "frequency": "continuous", "start_s": 1, "mechanism": "jamming"}],
            "worlds": [spec]}
    with pytest.raises(CampaignError) as err:
        parse_campaign(camp, "c.yaml")
    assert needle in str(err.value) and "worlds[0]" in str(err.value)


def test_campaign_leads_and_duplicate_worlds_are_checked() -> None:
    base = {"attacks": [{"name": "j", "operation": "delivery_prevention",
                         "frequency": "continuous", "start_s": 1, "mechanism": "jamming"}]}
    with pytest.raises(CampaignError, match=r"worlds\[1\].name: got 'a'; world name 'a' "):
        parse_campaign({**base, "worlds": [{"name": "a"}, {"name": "a"}]})
    with pytest.raises(CampaignError, match="lead 'waymo:1': expected 'real'"):
        parse_campaign({**base, "leads": ["waymo:1"]})
    assert parse_campaign({**base, "leads": ["real", "carma:5", "ngsim:2:3"]}).leads


def test_the_generalization_suite_spans_the_issue_s_worlds() -> None:
    camp = builtin_campaign("generalization")
    worlds = {w.name: w.apply(WorldConfig()) for w in camp.worlds or []}
    lags = sorted(w.vehicle.lag_s for w in worlds.values())
    assert lags[0] == 0.1 and lags[-1] == 0.6
    masses = [w.vehicle.mass_kg / w.vehicle.controller_mass for w in worlds.values()]
    assert min(masses) == pytest.approx(0.8) and max(masses) == pytest.approx(1.2)
    noise = [w.sensors.gap_noise_m / 0.05 for w in worlds.values()]
    assert min(noise) == pytest.approx(0.5) and max(noise) == pytest.approx(2.0)
    assert any(w.sensors.gap_offset_m != 0 for w in worlds.values())
    assert camp.leads == ["real"]
    assert all(a.start_s <= 10 for a in camp.attacks)  # the short NGSIM traces see them
    assert {a.operation for a in camp.attacks} == {"mutation", "fabrication",
                                                   "delivery_prevention"}
    assert np.isfinite([w.vehicle.lag_s for w in worlds.values()]).all()
