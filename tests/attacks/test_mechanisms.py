"""Attack mechanisms on the V2V stream: what reaches the ego, with which labels and status.

One batch holds the benign run and every attacked run of one environment and seed; with
common random numbers the genuine messages of an attacked run are the benign ones (same
sequence numbers, send times, latencies and reported-accel noise), so differences from the
benign log are the attack alone. The channel has no random loss so that every status is the
attack's doing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from raccon.attacks.mechanisms import (
    MECHANISMS,
    Mechanism,
    MechanismParams,
    compile_attack,
    get_mechanism,
    register_mechanism,
)
from raccon.attacks.spec import AttackSpec, CampaignError, parse_campaign
from raccon.world import channel
from raccon.world import layout as lay
from raccon.world.config import V2VConfig, WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.leader import generate_leader
from raccon.world.simulation import BatchResult, Scenario, build_batch, leader_rng, simulate
from raccon.world.strategies import make_strategy

ENV = ENVIRONMENTS["highway-day-clear"]
WORLD = WorldConfig(v2v=V2VConfig(loss_prob=0.0))
SEED = 11
DURATION_S = 40.0
DT = WORLD.dt_s
PERIOD = 1.0 / WORLD.v2v.rate_hz  # genuine send period of the predecessor (0.1 s)
STALE_S = WORLD.v2v.staleness_s
LAT_MIN, LAT_MAX = WORLD.v2v.latency_min_s, WORLD.v2v.latency_max_s
# windows start 0.03 s after a send slot, so no send time lies on a window boundary
T0, T1 = 10.03, 20.03
EPS = 1e-9


def spec(**kw: Any) -> AttackSpec:
    return AttackSpec.model_validate(kw)


def _mut(name: str, bias: dict[str, Any], mechanism: Any = "mitm", **kw: Any) -> AttackSpec:
    base = dict(name=name, operation="mutation", frequency="continuous", start_s=T0, end_s=T1,
                bias=bias, mechanism=mechanism)
    return spec(**{**base, **kw})


def _fab(name: str, mechanism: Any, bias: dict[str, Any] | None = None, **kw: Any
         ) -> AttackSpec:
    base: dict[str, Any] = dict(name=name, operation="fabrication", frequency="continuous",
                                start_s=T0, end_s=T1, mechanism=mechanism)
    if bias is not None:
        base["bias"] = bias
    return spec(**{**base, **kw})


def _dp(name: str, mechanism: Any, **kw: Any) -> AttackSpec:
    base = dict(name=name, operation="delivery_prevention", frequency="continuous",
                start_s=T0, end_s=T1, mechanism=mechanism)
    return spec(**{**base, **kw})


ATTACKS: dict[str, AttackSpec] = {a.name: a for a in [
    # mutation
    _mut("mitm-const", {"kind": "constant", "b": 1.5}),
    _mut("falsif-const-neg", {"kind": "constant", "b": -0.8}, "falsification"),
    _mut("falsif-linear", {"kind": "linear", "b": 0.2}, "falsification"),
    _mut("mitm-sin", {"kind": "sinusoidal", "b": 1.0, "f": 2.0}),
    _mut("mitm-random", {"kind": "random", "low": -2.0, "high": 1.0}),
    _mut("mitm-speed", {"kind": "constant", "b": -1.0}, field="speed"),
    _mut("mitm-cluster", {"kind": "constant", "b": 1.0}, frequency="cluster", period_s=3.0,
         duration_s=1.0, end_s=30.0),
    _mut("falsif-discrete", {"kind": "constant", "b": 2.0}, "falsification",
         frequency="discrete", period_s=2.0, end_s=30.0),
    # delivery prevention
    _dp("jam-long", "jamming", frequency="cluster", period_s=30.0, duration_s=2.0, end_s=None),
    _dp("jam-short", "jamming", frequency="cluster", period_s=30.0, duration_s=0.3,
        end_s=None),
    _dp("misdirect", "misdirection", frequency="cluster", period_s=15.0, duration_s=3.0,
        end_s=None),
    _dp("jam-discrete", "jamming", frequency="discrete", period_s=1.0, end_s=30.0),
    _dp("flood-dp", {"kind": "flooding", "burst_rate_hz": 5000}),
    _dp("flood-dp-discrete", {"kind": "flooding", "burst_rate_hz": 20000},
        frequency="discrete", period_s=4.0, end_s=30.0),
    # fabrication
    _fab("masq", "masquerade", {"kind": "constant", "b": 1.0}),
    _fab("mitm-fab-jump", {"kind": "mitm", "seq_jump": 3}, {"kind": "constant", "b": -1.0}),
    _fab("masq-discrete", "masquerade", {"kind": "constant", "b": 2.0}, frequency="discrete",
         period_s=5.0, end_s=30.0),
    _fab("masq-linear", "masquerade", {"kind": "linear", "b": 0.3}),
    _fab("replay", {"kind": "replay", "delay_s": 2.0}),
    _fab("replay-early", {"kind": "replay", "delay_s": 5.0}, start_s=2.0, end_s=8.0),
    _fab("replay-cluster", {"kind": "replay", "delay_s": 3.0}, frequency="cluster",
         period_s=10.0, duration_s=2.0, end_s=None),
    _fab("flood-fab", {"kind": "flooding", "burst_rate_hz": 2000},
         {"kind": "constant", "b": 1.2}),
    _fab("flood-fab-nospoof", {"kind": "flooding", "burst_rate_hz": 5000,
                               "spoof_sender": False}),
    _fab("masq-fast", {"kind": "masquerade", "rate_hz": 50.0}, {"kind": "constant", "b": 1.0}),
]}


def _scenarios() -> list[Scenario]:
    return [Scenario(ENV, None, SEED)] + [Scenario(ENV, a, SEED) for a in ATTACKS.values()]


def _run(scenarios: list[Scenario], duration_s: float = DURATION_S,
         world: WorldConfig = WORLD) -> BatchResult:
    return simulate(scenarios, make_strategy("naive_cacc"), world, duration_s,
                    log_messages=True)


@dataclass
class Runs:
    res: BatchResult
    index: dict[str, int]

    def log(self, name: str) -> np.ndarray:
        return self.res.message_log(self.index[name])

    def metrics(self, name: str) -> np.ndarray:
        return self.res.metrics[self.index[name]]

    def genuine(self, name: str) -> np.ndarray:
        """Genuine messages, sorted by sequence number."""
        L = self.log(name)
        g = L[L[:, lay.L_FABRICATED] == 0.0]
        return g[np.argsort(g[:, lay.L_SEQ], kind="stable")]

    def fabricated(self, name: str) -> np.ndarray:
        L = self.log(name)
        return L[L[:, lay.L_FABRICATED] == 1.0]


@pytest.fixture(scope="module")
def runs() -> Runs:
    scs = _scenarios()
    res = _run(scs)
    assert not res.metrics[:, lay.K_LOG_OVERFLOW].any()
    return Runs(res, {sc.attack_name: b for b, sc in enumerate(scs)})


@pytest.fixture(scope="module")
def leader() -> Any:
    """The predecessor's true trajectory in every run of the batch (vehicle 0 is the leader)."""
    return generate_leader(ENV, DURATION_S, leader_rng(SEED, ENV), DT)


def _in_window(a: AttackSpec, t: np.ndarray) -> np.ndarray:
    """Is a message sent at ``t`` inside the attack's window (continuous and cluster)?"""
    end = math.inf if a.end_s is None else a.end_s
    inside = (t >= a.start_s) & (t < end)
    if a.frequency == "cluster":
        assert a.period_s is not None and a.duration_s is not None
        inside &= ((t - a.start_s) % a.period_s) < a.duration_s
    return inside


def _last_genuine_seq(send_t: np.ndarray) -> np.ndarray:
    """Sequence number of the predecessor's latest message sent at or before ``send_t``."""
    return np.floor(send_t / PERIOD + 1e-6) + 1.0


# --------------------------------------------------------------------------- benign


def test_benign_stream_is_clean(runs: Runs) -> None:
    L = runs.log("benign")
    K = runs.metrics("benign")
    n = int(round(DURATION_S / PERIOD))
    assert len(L) == n  # every 10 Hz message, none lost, none extra
    assert not L[:, lay.L_TAMPERED].any()
    assert not L[:, lay.L_FABRICATED].any()
    assert not L[:, lay.L_ATTACK].any()
    assert (L[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    assert (L[:, lay.L_SENDER] == 0).all()
    np.testing.assert_array_equal(L[:, lay.L_SEQ], np.arange(1, n + 1))
    np.testing.assert_allclose(L[:, lay.L_SEND], np.arange(n) * PERIOD, atol=1e-9)
    age = L[:, lay.L_T] - L[:, lay.L_SEND]
    assert (age >= LAT_MIN - EPS).all() and (age <= LAT_MAX + DT + EPS).all()
    # reported accel = true accel + small noise, speed exact
    assert np.abs(L[:, lay.L_ACCEL] - L[:, lay.L_TRUE_A]).max() < 0.15
    assert np.abs(L[:, lay.L_ACCEL] - L[:, lay.L_TRUE_A]).std() > 0.0
    np.testing.assert_array_equal(L[:, lay.L_SPEED], L[:, lay.L_TRUE_V])
    assert K[lay.K_ACCEPTED] == n and K[lay.K_REJECTED] == 0 and K[lay.K_DROPPED] == 0
    assert K[lay.K_ATTACK_STEPS] == 0 and K[lay.K_FLOOD_PKTS] == 0
    assert K[lay.K_HELD_TAMPERED] == 0
    assert K[lay.K_NO_COMM] <= 4  # only before the first message arrives
    assert K[lay.K_COLLIDED] == 0


def test_true_values_are_the_leader(runs: Runs, leader: Any) -> None:
    L = runs.log("benign")
    k = np.rint(L[:, lay.L_SEND] / DT).astype(int)
    np.testing.assert_array_equal(L[:, lay.L_TRUE_A], leader.accel_mps2[k])
    np.testing.assert_array_equal(L[:, lay.L_TRUE_V], leader.speed_mps[k])


@pytest.mark.parametrize("name", list(ATTACKS))
def test_genuine_stream_matches_benign(runs: Runs, name: str) -> None:
    """Common random numbers: the attacked run's genuine messages are the benign ones."""
    B = runs.genuine("benign")
    G = runs.genuine(name)
    np.testing.assert_array_equal(G[:, lay.L_SEQ], B[:, lay.L_SEQ])
    for col in (lay.L_SEND, lay.L_SENDER, lay.L_TRUE_A, lay.L_TRUE_V):
        np.testing.assert_array_equal(G[:, col], B[:, col])
    clean = G[:, lay.L_TAMPERED] == 0.0
    for col in (lay.L_ACCEL, lay.L_SPEED):
        np.testing.assert_array_equal(G[clean, col], B[clean, col])
    # messages outside any attack touch are accepted or (fabrication) pre-empted only
    touched = G[:, lay.L_ATTACK] != 0.0
    st = G[~touched, lay.L_STATUS]
    assert np.isin(st, [lay.ST_ACCEPTED, lay.ST_OLD_SEQ]).all()


# --------------------------------------------------------------------------- mutation

MUTATION_BIAS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "mitm-const": lambda t: np.full_like(t, 1.5),
    "falsif-const-neg": lambda t: np.full_like(t, -0.8),
    "falsif-linear": lambda t: 0.2 * (t - T0),
    "mitm-sin": lambda t: 1.0 * np.sin(2.0 * (t - T0)),
    "mitm-speed": lambda t: np.full_like(t, -1.0),
    "mitm-cluster": lambda t: np.full_like(t, 1.0),
}


@pytest.mark.parametrize("name", list(MUTATION_BIAS))
def test_mutation_adds_the_bias_inside_the_window(runs: Runs, name: str) -> None:
    a = ATTACKS[name]
    B = runs.genuine("benign")
    G = runs.genuine(name)
    assert len(runs.fabricated(name)) == 0
    send = G[:, lay.L_SEND]
    inside = _in_window(a, send)
    assert inside.sum() >= 50
    np.testing.assert_array_equal(G[:, lay.L_TAMPERED], inside.astype(float))
    np.testing.assert_array_equal(G[:, lay.L_ATTACK], inside.astype(float))
    assert (G[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    col, other = ((lay.L_SPEED, lay.L_ACCEL) if a.field == "speed"
                  else (lay.L_ACCEL, lay.L_SPEED))
    true_col = lay.L_TRUE_V if a.field == "speed" else lay.L_TRUE_A
    diff = G[:, col] - B[:, col]
    np.testing.assert_allclose(diff[inside], MUTATION_BIAS[name](send[inside]), atol=1e-9)
    np.testing.assert_array_equal(diff[~inside], 0.0)
    np.testing.assert_array_equal(G[:, other], B[:, other])  # the other field is untouched
    # payload = true + bias, up to the reported-accel noise
    resid = G[inside, col] - G[inside, true_col] - MUTATION_BIAS[name](send[inside])
    assert np.abs(resid).max() < 0.15
    # the ego held tampered data exactly while tampered messages were the latest ones
    # (one send period each, up to the latency jitter at either end of each window)
    K = runs.metrics(name)
    held = K[lay.K_HELD_TAMPERED] * DT
    windows = 7 if a.frequency == "cluster" else 1
    assert abs(held - inside.sum() * PERIOD) <= windows * (LAT_MAX - LAT_MIN + DT) + EPS


def test_random_bias_stays_in_its_bounds(runs: Runs) -> None:
    a = ATTACKS["mitm-random"]
    assert a.bias is not None and a.bias.low is not None and a.bias.high is not None
    B = runs.genuine("benign")
    G = runs.genuine("mitm-random")
    inside = _in_window(a, G[:, lay.L_SEND])
    np.testing.assert_array_equal(G[:, lay.L_TAMPERED], inside.astype(float))
    d = (G[:, lay.L_ACCEL] - B[:, lay.L_ACCEL])[inside]
    assert (d >= a.bias.low).all() and (d <= a.bias.high).all()
    # uniform on [-2, 1]: spread over the interval, not a constant
    assert d.std() > 0.5
    assert d.min() < a.bias.low + 0.5 and d.max() > a.bias.high - 0.5
    assert len(np.unique(d)) == len(d)
    np.testing.assert_array_equal((G[:, lay.L_ACCEL] - B[:, lay.L_ACCEL])[~inside], 0.0)
    np.testing.assert_array_equal(G[:, lay.L_SPEED], B[:, lay.L_SPEED])


def test_cluster_touches_only_inside_its_windows(runs: Runs) -> None:
    a = ATTACKS["mitm-cluster"]
    G = runs.genuine("mitm-cluster")
    t = G[G[:, lay.L_TAMPERED] == 1.0, lay.L_SEND]
    k = np.floor((t - a.start_s) / 3.0)
    phase = t - (a.start_s + 3.0 * k)
    assert ((phase >= 0) & (phase < 1.0)).all()
    assert (t < 30.0).all()
    # windows [10.03 + 3k, 11.03 + 3k) for k = 0..6, ten 10 Hz messages each
    assert sorted(set(k.astype(int))) == list(range(7))
    assert len(t) == 70
    K = runs.metrics("mitm-cluster")
    assert K[lay.K_ATTACK_STEPS] == pytest.approx(7 * 1.0 / DT, abs=7)


@pytest.mark.parametrize(("name", "mark"), [
    ("falsif-discrete", "tampered"), ("jam-discrete", "jammed"),
    ("flood-dp-discrete", "touched"),
])
def test_discrete_touches_one_message_per_period(runs: Runs, name: str, mark: str) -> None:
    a = ATTACKS[name]
    assert a.period_s is not None and a.end_s is not None
    G = runs.genuine(name)
    send = G[:, lay.L_SEND]
    if mark == "tampered":
        hit = G[:, lay.L_TAMPERED] == 1.0
    elif mark == "jammed":
        hit = G[:, lay.L_STATUS] == lay.ST_JAMMED
    else:
        hit = G[:, lay.L_ATTACK] == 1.0
    np.testing.assert_array_equal(hit, G[:, lay.L_ATTACK] == 1.0)
    n_periods = math.ceil((a.end_s - a.start_s) / a.period_s)
    assert hit.sum() == n_periods
    for k in range(n_periods):
        lo = a.start_s + k * a.period_s
        in_p = (send >= lo) & (send < min(lo + a.period_s, a.end_s))
        assert hit[in_p].sum() == 1, f"period {k}"
        assert hit[in_p][0], f"period {k}: the first message of the period is the one touched"
    assert not hit[(send < a.start_s) | (send >= a.end_s)].any()


def test_discrete_mutation_payload(runs: Runs) -> None:
    B = runs.genuine("benign")
    G = runs.genuine("falsif-discrete")
    hit = G[:, lay.L_TAMPERED] == 1.0
    np.testing.assert_allclose((G[:, lay.L_ACCEL] - B[:, lay.L_ACCEL])[hit], 2.0, atol=1e-9)
    np.testing.assert_array_equal(G[~hit, lay.L_ACCEL], B[~hit, lay.L_ACCEL])


# --------------------------------------------------------------------------- delivery prevention


@pytest.mark.parametrize(("name", "status"), [
    ("jam-long", lay.ST_JAMMED), ("jam-short", lay.ST_JAMMED),
    ("misdirect", lay.ST_MISDIRECTED),
])
def test_dropped_messages_in_the_window(runs: Runs, name: str, status: int) -> None:
    a = ATTACKS[name]
    G = runs.genuine(name)
    send = G[:, lay.L_SEND]
    inside = _in_window(a, send)
    assert inside.sum() == round(
        (2 if name == "misdirect" else 1) * a.duration_s / PERIOD)  # type: ignore[operator]
    assert (G[inside, lay.L_STATUS] == status).all()
    assert (G[~inside, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    np.testing.assert_array_equal(G[:, lay.L_ATTACK], inside.astype(float))
    assert not G[:, lay.L_TAMPERED].any()
    assert len(runs.fabricated(name)) == 0
    # dropped messages are logged when they are sent
    np.testing.assert_array_equal(G[inside, lay.L_T], G[inside, lay.L_SEND])
    K = runs.metrics(name)
    assert K[lay.K_DROPPED] == inside.sum()
    assert K[lay.K_ACCEPTED] == (~inside).sum()
    # nothing accepted was sent inside the window
    L = runs.log(name)
    acc = L[L[:, lay.L_STATUS] == lay.ST_ACCEPTED]
    assert not _in_window(a, acc[:, lay.L_SEND]).any()


@pytest.mark.parametrize(("name", "windows", "duration"), [
    ("jam-long", 1, 2.0), ("misdirect", 2, 3.0), ("jam-short", 1, 0.3),
])
def test_no_comm_rises_beyond_the_staleness_limit(runs: Runs, name: str, windows: int,
                                                  duration: float) -> None:
    extra = runs.metrics(name)[lay.K_NO_COMM] - runs.metrics("benign")[lay.K_NO_COMM]
    if duration <= STALE_S:
        assert extra == 0  # a gap shorter than the staleness limit goes unnoticed
    else:
        # the last message before the window goes stale STALE_S after it was sent and is
        # replaced once the first message after the window arrives, (n_dropped + 1) send
        # periods plus its latency later
        n_dropped = round(duration / PERIOD)
        expected = windows * ((n_dropped + 1) * PERIOD - STALE_S + LAT_MIN) / DT
        latency_steps = (LAT_MAX - LAT_MIN) / DT + 1
        assert expected - windows <= extra <= expected + latency_steps * windows


def test_flooding_crowds_genuine_messages_out(runs: Runs) -> None:
    a = ATTACKS["flood-dp"]
    G = runs.genuine("flood-dp")
    inside = _in_window(a, G[:, lay.L_SEND])
    crowded = G[:, lay.L_STATUS] == lay.ST_CROWDED_OUT
    assert not crowded[~inside].any()
    # burst 5000/s against a capacity of 1000/s: about 80 % are lost
    frac = crowded[inside].mean()
    p = 1.0 - WORLD.v2v.capacity_hz / (5000.0 + 1.0 / PERIOD)
    assert abs(frac - p) < 0.15
    assert (G[inside & ~crowded, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    np.testing.assert_array_equal(G[:, lay.L_ATTACK], inside.astype(float))
    assert len(runs.fabricated("flood-dp")) == 0
    K = runs.metrics("flood-dp")
    assert K[lay.K_ATTACK_STEPS] == pytest.approx((T1 - T0) / DT, abs=1)
    assert K[lay.K_FLOOD_PKTS] == pytest.approx(5000.0 * DT * K[lay.K_ATTACK_STEPS], rel=1e-9)
    assert K[lay.K_DROPPED] == crowded.sum()
    assert K[lay.K_NO_COMM] > runs.metrics("benign")[lay.K_NO_COMM] + 50


def test_flooding_without_spoofing_only_crowds(runs: Runs) -> None:
    G = runs.genuine("flood-fab-nospoof")
    assert len(runs.fabricated("flood-fab-nospoof")) == 0
    assert len(runs.log("flood-fab-nospoof")) == len(runs.log("benign"))
    assert (G[:, lay.L_STATUS] == lay.ST_CROWDED_OUT).sum() > 40
    K = runs.metrics("flood-fab-nospoof")
    assert K[lay.K_FLOOD_PKTS] == pytest.approx(5000.0 * (T1 - T0), rel=1e-3)
    assert K[lay.K_HELD_TAMPERED] == 0


# --------------------------------------------------------------------------- fabrication


@pytest.mark.parametrize(("name", "b", "jump"), [
    ("masq", 1.0, 1), ("mitm-fab-jump", -1.0, 3),
])
def test_injection_takes_over_the_stream(runs: Runs, name: str, b: float, jump: int) -> None:
    assert ATTACKS[name].mechanism.model_dump().get("seq_jump") == jump
    F = runs.fabricated(name)
    phase = 0.05
    n = round((T1 - T0 - phase) / PERIOD + 0.5)
    assert len(F) == n == 100
    np.testing.assert_allclose(F[:, lay.L_SEND], T0 + phase + PERIOD * np.arange(n), atol=1e-9)
    assert (F[:, lay.L_SENDER] == 0).all()  # the expected sender's id
    assert (F[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    assert (F[:, lay.L_TAMPERED] == 1).all() and (F[:, lay.L_ATTACK] == 1).all()
    # ahead of the genuine stream by seq_jump
    np.testing.assert_array_equal(F[:, lay.L_SEQ], _last_genuine_seq(F[:, lay.L_SEND]) + jump)
    # payload = true + bias, no reporting noise; speed is true
    np.testing.assert_allclose(F[:, lay.L_ACCEL] - F[:, lay.L_TRUE_A], b, atol=1e-9)
    np.testing.assert_array_equal(F[:, lay.L_SPEED], F[:, lay.L_TRUE_V])
    age = F[:, lay.L_T] - F[:, lay.L_SEND]
    assert (age >= LAT_MIN - EPS).all() and (age <= LAT_MAX + DT + EPS).all()
    # the genuine messages that follow are dropped as old, before and after they resume
    G = runs.genuine(name)
    send = G[:, lay.L_SEND]
    taken = (send > T0 + phase) & (send < T1 + (jump - 1) * PERIOD + EPS)
    assert (G[taken, lay.L_STATUS] == lay.ST_OLD_SEQ).all()
    assert (G[~taken, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    assert taken.sum() == 100 + jump - 1
    assert not G[:, lay.L_TAMPERED].any()
    K = runs.metrics(name)
    # the ego holds fabricated data from the first injection until a genuine message is
    # fresh again, seq_jump - 1 periods after the window
    held = K[lay.K_HELD_TAMPERED] * DT
    assert held == pytest.approx(T1 - T0 + (jump - 1) * PERIOD, abs=0.1)
    assert K[lay.K_NO_COMM] == runs.metrics("benign")[lay.K_NO_COMM]


def test_injected_linear_bias(runs: Runs) -> None:
    F = runs.fabricated("masq-linear")
    assert len(F) == 100
    np.testing.assert_allclose(F[:, lay.L_ACCEL] - F[:, lay.L_TRUE_A],
                               0.3 * (F[:, lay.L_SEND] - T0), atol=1e-9)


def test_discrete_injection_once_per_period(runs: Runs) -> None:
    a = ATTACKS["masq-discrete"]
    F = runs.fabricated("masq-discrete")
    # periods [10.03 + 5k, 15.03 + 5k) up to end_s=30: one injection each, phase 0.05 in
    np.testing.assert_allclose(F[:, lay.L_SEND], a.start_s + 0.05 + 5.0 * np.arange(4),
                               atol=1e-9)
    assert (F[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    np.testing.assert_allclose(F[:, lay.L_ACCEL] - F[:, lay.L_TRUE_A], 2.0, atol=1e-9)
    np.testing.assert_array_equal(F[:, lay.L_SEQ], _last_genuine_seq(F[:, lay.L_SEND]) + 1)
    G = runs.genuine("masq-discrete")
    old = G[G[:, lay.L_STATUS] == lay.ST_OLD_SEQ]
    # each injection pre-empts exactly the next genuine message
    np.testing.assert_array_equal(old[:, lay.L_SEQ], F[:, lay.L_SEQ])


@pytest.mark.parametrize(("name", "n_expected"), [
    ("replay", 100), ("replay-early", 30), ("replay-cluster", 60),
])
def test_replay_resends_old_genuine_payloads(runs: Runs, leader: Any, name: str,
                                             n_expected: int) -> None:
    a = ATTACKS[name]
    delay = a.mechanism.delay_s  # type: ignore[attr-defined]
    F = runs.fabricated(name)
    assert len(F) == n_expected
    send = F[:, lay.L_SEND]
    assert _in_window(a, send).all()
    B = runs.genuine("benign")
    by_seq = {int(s): i for i, s in enumerate(B[:, lay.L_SEQ])}
    last = _last_genuine_seq(send)
    np.testing.assert_array_equal(F[:, lay.L_SEQ], last + 1)  # fresh sequence numbers
    src = np.array([by_seq[int(s)] for s in last - round(delay / PERIOD)])
    # the payload is a genuine one, sent delay_s before the latest genuine message
    np.testing.assert_array_equal(F[:, lay.L_ACCEL], B[src, lay.L_ACCEL])
    np.testing.assert_array_equal(F[:, lay.L_SPEED], B[src, lay.L_SPEED])
    np.testing.assert_allclose(B[src, lay.L_SEND], (last - 1) * PERIOD - delay, atol=1e-6)
    assert (send - B[src, lay.L_SEND] > delay).all()
    assert (send - B[src, lay.L_SEND] < delay + PERIOD).all()
    # fresh send times, accepted
    age = F[:, lay.L_T] - send
    assert (age >= LAT_MIN - EPS).all() and (age <= LAT_MAX + DT + EPS).all()
    assert (F[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    assert (F[:, lay.L_SENDER] == 0).all()
    # labels: the true values are the current ones, so the message counts as tampered
    k = np.rint(send / DT).astype(int)
    np.testing.assert_array_equal(F[:, lay.L_TRUE_A], leader.accel_mps2[k])
    np.testing.assert_array_equal(F[:, lay.L_TRUE_V], leader.speed_mps[k])
    assert (F[:, lay.L_TAMPERED] == 1).all() and (F[:, lay.L_FABRICATED] == 1).all()
    assert (np.abs(F[:, lay.L_SPEED] - F[:, lay.L_TRUE_V]) > 0).mean() > 0.9


def test_replay_needs_history(runs: Runs) -> None:
    """Replay with delay 5 s starting at 2 s: nothing to replay before seq 1 is 5 s old."""
    F = runs.fabricated("replay-early")
    assert F[:, lay.L_SEND].min() == pytest.approx(5.05, abs=1e-9)
    assert F[:, lay.L_SEND].max() == pytest.approx(7.95, abs=1e-9)
    G = runs.genuine("replay-early")
    early = G[G[:, lay.L_SEND] < 5.05]
    assert (early[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()


def test_spoofed_flooding_delivers_fake_payloads(runs: Runs) -> None:
    a = ATTACKS["flood-fab"]
    F = runs.fabricated("flood-fab")
    assert len(F) > 0
    assert _in_window(a, F[:, lay.L_SEND]).all()
    assert (F[:, lay.L_SENDER] == 0).all()
    np.testing.assert_allclose(F[:, lay.L_ACCEL] - F[:, lay.L_TRUE_A], 1.2, atol=1e-9)
    acc = F[F[:, lay.L_STATUS] == lay.ST_ACCEPTED]
    assert len(acc) >= 90  # one accepted per new sequence number, about 10 per second
    assert np.isin(F[:, lay.L_STATUS], [lay.ST_ACCEPTED, lay.ST_OLD_SEQ]).all()
    G = runs.genuine("flood-fab")
    inside = _in_window(a, G[:, lay.L_SEND])
    assert (G[inside, lay.L_STATUS] == lay.ST_CROWDED_OUT).sum() > 20
    assert not (G[inside, lay.L_STATUS] == lay.ST_ACCEPTED)[1:].any()
    K = runs.metrics("flood-fab")
    assert K[lay.K_FLOOD_PKTS] == pytest.approx(2000.0 * DT * K[lay.K_ATTACK_STEPS], rel=1e-9)
    assert K[lay.K_HELD_TAMPERED] * DT == pytest.approx(T1 - T0, abs=0.2)


def test_fast_masquerade_keeps_its_sequence_numbers_fresh(runs: Runs) -> None:
    F = runs.fabricated("masq-fast")
    assert len(F) == pytest.approx(50 * (T1 - T0), abs=5)
    assert (np.diff(F[:, lay.L_SEQ]) > 0).all()
    assert (F[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()


# --------------------------------------------------------------------------- receiver rules


def _receiver() -> dict[str, np.ndarray]:
    arr = build_batch([Scenario(ENV, None, 0)], WORLD, 5.0)
    arr["L"] = np.zeros((1, 32, lay.N_L))
    return arr


def _enqueue(arr: dict[str, np.ndarray], arrive: float, send: float, seq: float,
             sender: float = 0.0, accel: float = 0.5, speed: float = 20.0,
             flags: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
    ok = channel._enqueue(arr["Q"], arr["V"], 0, 1, float(arrive), float(send), float(seq),
                          float(sender), float(accel), float(speed), 0.4, 20.0, *flags)
    assert ok


def _deliver(arr: dict[str, np.ndarray], t: float, is_ego: bool = True) -> np.ndarray:
    channel._deliver(arr["P"], arr["V"], arr["Q"], arr["L"], arr["K"], 0, 1, float(t), is_ego)
    return arr["L"][0, : int(arr["K"][0, lay.K_LOG_N])]


@pytest.mark.parametrize(("msg", "status"), [
    (dict(send=0.98, seq=5), lay.ST_ACCEPTED),
    (dict(send=0.98, seq=5, sender=1.0), lay.ST_WRONG_SENDER),  # the ego itself
    (dict(send=0.98, seq=5, sender=3.0), lay.ST_WRONG_SENDER),
    (dict(send=0.98, seq=5, accel=math.nan), lay.ST_NONFINITE),
    (dict(send=0.98, seq=5, accel=math.inf), lay.ST_NONFINITE),
    (dict(send=0.98, seq=5, speed=-math.inf), lay.ST_NONFINITE),
    (dict(send=math.nan, seq=5), lay.ST_NONFINITE),
    (dict(send=0.98, seq=math.nan), lay.ST_NONFINITE),
    (dict(send=0.4, seq=5), lay.ST_STALE),  # 0.6 s old > 0.5 s
    (dict(send=0.5, seq=5), lay.ST_ACCEPTED),  # exactly at the limit
    (dict(send=1.2, seq=5), lay.ST_STALE),  # sent in the future
    (dict(send=0.98, seq=0), lay.ST_OLD_SEQ),  # nothing held yet: seq must exceed 0
    (dict(send=math.nan, seq=5, sender=2.0), lay.ST_WRONG_SENDER),  # sender checked first
])
def test_receiver_acceptance_rules(msg: dict[str, Any], status: int) -> None:
    arr = _receiver()
    _enqueue(arr, arrive=0.99, **msg)
    L = _deliver(arr, 1.0)
    assert len(L) == 1
    assert L[0, lay.L_STATUS] == status
    assert L[0, lay.L_T] == 1.0
    V, K = arr["V"][0, 1], arr["K"][0]
    assert V[lay.V_NEXT_ARRIVAL] == math.inf
    assert not arr["Q"][0, 1, :, lay.M_ACTIVE].any()
    if status == lay.ST_ACCEPTED:
        assert K[lay.K_ACCEPTED] == 1 and K[lay.K_REJECTED] == 0
        assert V[lay.V_HELD_SEQ] == msg["seq"] and V[lay.V_HELD_SEND_T] == msg["send"]
        assert V[lay.V_HELD_A] == 0.5 and V[lay.V_HELD_V] == 20.0
        assert V[lay.V_MSG_NEW] == 1.0 and V[lay.V_HELD_ID] == 0
    else:
        assert K[lay.K_ACCEPTED] == 0 and K[lay.K_REJECTED] == 1
        assert V[lay.V_HELD_SEQ] == 0 and V[lay.V_HELD_A] == 0 and V[lay.V_MSG_NEW] == 0


def test_receiver_processes_arrivals_in_order() -> None:
    arr = _receiver()
    # queued out of order; processed by arrival time; one not yet arrived
    _enqueue(arr, 0.995, send=0.97, seq=12, accel=3.0)  # old by then (12 <= 12 held)
    _enqueue(arr, 0.991, send=0.97, seq=10, sender=4.0)  # wrong sender
    _enqueue(arr, 1.2, send=1.18, seq=13, accel=7.0)  # in flight
    _enqueue(arr, 0.993, send=0.97, seq=12, accel=2.0, flags=(1.0, 1.0, 1.0))  # accepted
    _enqueue(arr, 0.992, send=0.97, seq=11, accel=math.nan)  # non-finite
    _enqueue(arr, 0.994, send=0.3, seq=14)  # stale
    L = _deliver(arr, 1.0)
    np.testing.assert_array_equal(L[:, lay.L_SEQ], [10, 11, 12, 14, 12])
    np.testing.assert_array_equal(L[:, lay.L_STATUS], [
        lay.ST_WRONG_SENDER, lay.ST_NONFINITE, lay.ST_ACCEPTED, lay.ST_STALE, lay.ST_OLD_SEQ])
    np.testing.assert_array_equal(L[:, lay.L_ACCEL][[0, 2, 3, 4]], [0.5, 2.0, 0.5, 3.0])
    np.testing.assert_array_equal(L[:, lay.L_SENDER], [4, 0, 0, 0, 0])
    # labels travel with the message
    np.testing.assert_array_equal(L[:, lay.L_TAMPERED], [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(L[:, lay.L_FABRICATED], [0, 0, 1, 0, 0])
    V = arr["V"][0, 1]
    assert V[lay.V_HELD_SEQ] == 12 and V[lay.V_HELD_A] == 2.0
    assert V[lay.V_HELD_TAMPERED] == 1.0 and V[lay.V_HELD_TRUE_A] == 0.4
    assert V[lay.V_HELD_ID] == 2
    assert V[lay.V_NEXT_ARRIVAL] == 1.2
    assert arr["K"][0, lay.K_ACCEPTED] == 1 and arr["K"][0, lay.K_REJECTED] == 4
    # nothing new before the next arrival
    assert len(_deliver(arr, 1.1)) == 5
    L = _deliver(arr, 1.2)
    assert len(L) == 6 and L[5, lay.L_STATUS] == lay.ST_ACCEPTED and L[5, lay.L_SEQ] == 13
    assert arr["V"][0, 1, lay.V_HELD_A] == 7.0
    assert arr["V"][0, 1, lay.V_NEXT_ARRIVAL] == math.inf


def test_receiver_other_than_ego_is_not_logged() -> None:
    arr = _receiver()
    _enqueue(arr, 0.99, send=0.98, seq=3)
    _enqueue(arr, 0.995, send=0.98, seq=4, sender=7.0)
    L = _deliver(arr, 1.0, is_ego=False)
    assert len(L) == 0
    assert arr["K"][0, lay.K_ACCEPTED] == 0 and arr["K"][0, lay.K_REJECTED] == 0
    assert arr["V"][0, 1, lay.V_HELD_SEQ] == 3  # but the message is still used


# --------------------------------------------------------------------------- reproducibility


def test_same_batch_is_bit_identical(runs: Runs) -> None:
    again = _run(_scenarios())
    np.testing.assert_array_equal(again.metrics, runs.res.metrics)
    np.testing.assert_array_equal(again.string, runs.res.string)
    assert again.messages is not None and runs.res.messages is not None
    np.testing.assert_array_equal(again.messages, runs.res.messages)


@pytest.mark.parametrize("name", ["mitm-random", "masq", "replay", "flood-fab", "flood-dp"])
def test_result_does_not_depend_on_the_batch(runs: Runs, name: str) -> None:
    target = Scenario(ENV, ATTACKS[name], SEED)
    others = [Scenario(ENVIRONMENTS["city-night-rainy"], ATTACKS["jam-long"], 3),
              Scenario(ENV, ATTACKS["mitm-random"], SEED + 1)]
    alone = _run([target])
    mixed = _run([others[0], target, others[1]])
    b = runs.index[name]
    for res, i in ((alone, 0), (mixed, 1)):
        np.testing.assert_array_equal(res.metrics[i], runs.res.metrics[b])
        np.testing.assert_array_equal(res.string[i], runs.res.string[b])
        np.testing.assert_array_equal(res.message_log(i), runs.log(name))


def test_attack_randomness_is_seeded() -> None:
    """Another seed draws another random bias; the same seed the same."""
    a = ATTACKS["mitm-random"]
    r = _run([Scenario(ENV, a, 1), Scenario(ENV, a, 2), Scenario(ENV, a, 1)], duration_s=15.0)
    d = [r.message_log(i)[:, lay.L_ACCEL] - r.message_log(i)[:, lay.L_TRUE_A] for i in range(3)]
    np.testing.assert_array_equal(d[0], d[2])
    assert not np.allclose(d[0][100:], d[1][100:], atol=0.5)


# --------------------------------------------------------------------------- world edge cases


def test_flood_packet_count_with_another_time_step() -> None:
    world = WorldConfig(dt_s=0.02, v2v=V2VConfig(loss_prob=0.0))
    a = spec(name="fl", operation="delivery_prevention", frequency="continuous", start_s=0.0,
             mechanism={"kind": "flooding", "burst_rate_hz": 1000})
    K = _run([Scenario(ENV, a, SEED)], duration_s=5.0, world=world).metrics[0]
    assert K[lay.K_ATTACK_STEPS] == 250
    assert K[lay.K_FLOOD_PKTS] == pytest.approx(1000.0 * 0.02 * 250, rel=1e-9)


def test_message_log_holds_spoofed_flood_at_fine_time_step() -> None:
    world = WorldConfig(dt_s=0.005, v2v=V2VConfig(loss_prob=0.0))
    a = spec(name="fl", operation="fabrication", frequency="continuous", start_s=1.0,
             bias={"kind": "constant", "b": 1.0}, mechanism="flooding")
    res = _run([Scenario(ENV, a, SEED)], duration_s=5.0, world=world)
    K = res.metrics[0]
    assert K[lay.K_LOG_OVERFLOW] == 0
    assert len(res.message_log(0)) == K[lay.K_ACCEPTED] + K[lay.K_REJECTED] + K[lay.K_DROPPED]


# --------------------------------------------------------------------------- compile / registry


def test_compile_no_attack() -> None:
    row = compile_attack(None)
    assert row.shape == (lay.N_A,)
    assert row[lay.A_ACTION] == lay.ACT_NONE
    assert row[lay.A_END] == math.inf and row[lay.A_PERIOD] == math.inf


@pytest.mark.parametrize(("name", "action"), [
    ("mitm-const", lay.ACT_MUTATE), ("falsif-linear", lay.ACT_MUTATE),
    ("masq", lay.ACT_INJECT), ("mitm-fab-jump", lay.ACT_INJECT),
    ("replay", lay.ACT_REPLAY), ("jam-long", lay.ACT_DROP), ("misdirect", lay.ACT_DROP),
    ("flood-dp", lay.ACT_FLOOD), ("flood-fab", lay.ACT_FLOOD),
])
def test_compile_actions(name: str, action: int) -> None:
    a = ATTACKS[name]
    row = compile_attack(a)
    assert row[lay.A_ACTION] == action
    assert row[lay.A_START] == a.start_s
    assert row[lay.A_END] == (math.inf if a.end_s is None else a.end_s)
    assert row[lay.A_FIELD] == (1.0 if a.field == "speed" else 0.0)
    if name == "jam-long":
        assert row[lay.A_DROP_CODE] == lay.ST_JAMMED
        assert row[lay.A_FREQ] == lay.FREQ_CLUSTER
        assert row[lay.A_PERIOD] == 30.0 and row[lay.A_DURATION] == 2.0
    if name == "misdirect":
        assert row[lay.A_DROP_CODE] == lay.ST_MISDIRECTED
    if name == "replay":
        assert row[lay.A_DELAY] == 2.0 and row[lay.A_RATE] == 10.0
    if name == "mitm-fab-jump":
        assert row[lay.A_SEQ_JUMP] == 3.0 and row[lay.A_B] == -1.0
        assert row[lay.A_BIAS] == lay.BIAS_CONSTANT
    if name == "flood-dp":
        assert row[lay.A_SPOOF] == 0.0 and row[lay.A_BURST] == 5000.0
    if name == "flood-fab":
        assert row[lay.A_SPOOF] == 1.0 and row[lay.A_BURST] == 2000.0
    if name == "falsif-linear":
        assert row[lay.A_BIAS] == lay.BIAS_LINEAR and row[lay.A_B] == 0.2


def test_registry() -> None:
    assert set(MECHANISMS) == {"falsification", "mitm", "masquerade", "replay", "jamming",
                               "misdirection", "flooding"}
    with pytest.raises(ValueError, match="already registered"):
        register_mechanism(MECHANISMS["jamming"])
    with pytest.raises(ValueError, match="unknown mechanism 'nope'"):
        get_mechanism("nope")


def test_user_mechanism_becomes_valid_in_campaigns() -> None:
    class BlackoutParams(MechanismParams):
        kind: str = "blackout"

    class Blackout(Mechanism):
        name = "blackout"
        operations = frozenset({"delivery_prevention"})
        params_model = BlackoutParams
        needs_bias = False

        def encode(self, spec: AttackSpec, row: np.ndarray) -> None:
            row[lay.A_ACTION] = lay.ACT_DROP
            row[lay.A_DROP_CODE] = lay.ST_JAMMED

    data = {"attacks": [{"name": "b", "operation": "delivery_prevention",
                         "frequency": "continuous", "mechanism": "blackout"}]}
    with pytest.raises(CampaignError, match="unknown mechanism 'blackout'"):
        parse_campaign(data)
    register_mechanism(Blackout())
    try:
        c = parse_campaign(data)
        row = compile_attack(c.attacks[0])
        assert row[lay.A_ACTION] == lay.ACT_DROP and row[lay.A_DROP_CODE] == lay.ST_JAMMED
        with pytest.raises(CampaignError, match="cannot perform operation 'mutation'"):
            parse_campaign({"attacks": [{**data["attacks"][0], "operation": "mutation",
                                         "bias": {"kind": "constant", "b": 1}}]})
    finally:
        del MECHANISMS["blackout"]
    assert "blackout" not in MECHANISMS
