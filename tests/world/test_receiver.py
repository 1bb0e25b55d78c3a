"""The V2V receiver's bounded, resynchronising sequence window (``channel._deliver``).

Before the window, the receiver accepted any fresh right-sender message whose sequence number
exceeded the held one, with no upper bound and no way back: one forged message numbered
``held + 1e6`` (or ``2**63 - 1``) made it reject every genuine message for the rest of the
drive as old, and naive CACC kept the forged value (on this file's emergency stop the ego
then hit its predecessor at 33.2 s). :func:`_old_rule` replays that rule on a message log, so
the tests below show what it would have done beside what the receiver does now.

Now a number more than ``(t - t_held) * rate + SEQ_SLACK`` ahead is rejected as
``ST_SEQ_JUMP``, and ``RESYNC_RUN`` consecutive fresh right-sender messages from another
counter (a restarted sender) become the new base.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from raccon.attacks.spec import AttackSpec
from raccon.world import channel, engine
from raccon.world import layout as lay
from raccon.world import simulation as sim
from raccon.world.config import V2VConfig, WorldConfig
from raccon.world.environments import ENVIRONMENTS
from raccon.world.simulation import BatchResult, Scenario, build_batch, simulate
from raccon.world.strategies import make_strategy
from tests.leads import emergency_stop_lead

ENV = ENVIRONMENTS["highway-day-clear"]
LOSSLESS = WorldConfig(v2v=V2VConfig(loss_prob=0.0))
DEFAULT = WorldConfig()  # 2 % random loss
PERIOD = 1.0 / DEFAULT.v2v.rate_hz
STALE = DEFAULT.v2v.staleness_s
SLACK = channel.SEQ_SLACK
RUN = int(channel.RESYNC_RUN)
T_ATTACK = 10.03  # 0.03 s after a send slot of the predecessor


def _masquerade(seq_jump: int, *, single: bool = True, b: float = 2.0,
                name: str = "masq") -> AttackSpec:
    """A masquerade from ``T_ATTACK``: one forged message (``single``) or 10 s at 10 Hz."""
    window: dict[str, Any] = (
        dict(frequency="discrete", period_s=50.0, end_s=T_ATTACK + 0.5) if single
        else dict(frequency="continuous", end_s=T_ATTACK + 10.0))
    return AttackSpec.model_validate(dict(
        name=name, operation="fabrication", start_s=T_ATTACK,
        bias={"kind": "constant", "b": b},
        mechanism={"kind": "masquerade", "seq_jump": seq_jump}, **window))


def _run(scenarios: list[Scenario], world: WorldConfig, duration_s: float,
         traces: bool = False) -> BatchResult:
    res = simulate(scenarios, make_strategy("naive_cacc"), world, duration_s,
                   log_messages=True, record_traces=traces)
    assert not res.metrics[:, lay.K_LOG_OVERFLOW].any()
    return res


def _receiver_rows(L: np.ndarray) -> np.ndarray:
    """Log rows the receiver judged (drops on the way are logged with codes >= 10)."""
    return L[L[:, lay.L_STATUS] < lay.ST_LOST]


def _old_rule(L: np.ndarray, sender: int = 0, stale: float = STALE) -> np.ndarray:
    """Statuses the receiver gave before the window, replayed on the rows it judged."""
    held = 0.0
    out = np.empty(len(L))
    for i, row in enumerate(L):
        t, send, seq = row[lay.L_T], row[lay.L_SEND], row[lay.L_SEQ]
        if row[lay.L_SENDER] != sender:
            st = lay.ST_WRONG_SENDER
        elif not np.isfinite(row[[lay.L_ACCEL, lay.L_SPEED, lay.L_SEND, lay.L_SEQ]]).all():
            st = lay.ST_NONFINITE
        elif seq <= held:
            st = lay.ST_OLD_SEQ
        elif t - send > stale or send > t + 1e-9:
            st = lay.ST_STALE
        else:
            st = lay.ST_ACCEPTED
            held = seq
        out[i] = st
    return out


# ------------------------------------------------------------------ forged jumps, world level


@pytest.mark.parametrize("world", [LOSSLESS, DEFAULT], ids=["lossless", "loss-2pct"])
def test_one_forged_huge_jump_no_longer_locks_the_receiver_out(world: WorldConfig) -> None:
    attack = _masquerade(1_000_000)
    res = _run([Scenario(ENV, None, 0), Scenario(ENV, attack, 0)], world, 60.0, traces=True)
    benign, attacked = res.message_log(0), res.message_log(1)
    fab = attacked[attacked[:, lay.L_FABRICATED] == 1.0]
    assert len(fab) == 1
    assert fab[0, lay.L_STATUS] == lay.ST_SEQ_JUMP
    assert fab[0, lay.L_SENDER] == 0  # the right sender, fresh and finite: only the jump
    assert fab[0, lay.L_T] - fab[0, lay.L_SEND] <= world.v2v.latency_max_s + world.dt_s
    genuine = attacked[attacked[:, lay.L_FABRICATED] == 0.0]
    # every genuine message is judged as in the benign run: nothing locked out
    np.testing.assert_array_equal(genuine, benign)
    # the rule before the window would have rejected every genuine message after it
    judged = _receiver_rows(attacked)
    old = _old_rule(judged)
    after = judged[:, lay.L_T] > fab[0, lay.L_T]
    assert (old[after] == lay.ST_OLD_SEQ).all() and after.sum() > 450
    # the held message never leaves the genuine stream: same held numbers, same drive
    K = res.metrics
    assert K[1, lay.K_HELD_TAMPERED] == 0
    assert K[1, lay.K_REJECTED] == 1 and K[1, lay.K_ACCEPTED] == K[0, lay.K_ACCEPTED]
    np.testing.assert_array_equal(res.trace(1)[:, lay.T_HELD_SEQ], res.trace(0)[:, lay.T_HELD_SEQ])
    np.testing.assert_array_equal(res.trace(1)[:, lay.T_V2V_A], res.trace(0)[:, lay.T_V2V_A])
    same = [lay.K_COLLIDED, lay.K_MIN_GAP, lay.K_MIN_TTC, lay.K_THW_MIN, lay.K_THW_SUM,
            lay.K_ACC_SQ, lay.K_JERK_SQ, lay.K_PEAK_DECEL, lay.K_CA_MODE, lay.K_NO_COMM,
            lay.K_DROPPED]
    np.testing.assert_array_equal(K[1, same], K[0, same])


def test_one_forged_message_no_longer_hides_a_later_emergency_stop() -> None:
    """Before the window the forged +2 m/s^2 stayed held for good, hid the emergency stop at
    30 s and naive CACC collided at 33.2 s; now it is rejected and the drive is the benign one.
    """
    lead = emergency_stop_lead(ENV.d_max_mps2)
    res = _run([Scenario(ENV, None, 0, lead), Scenario(ENV, _masquerade(1_000_000), 0, lead)],
               DEFAULT, 59.0)
    K = res.metrics
    assert K[0, lay.K_COLLIDED] == 0 and K[1, lay.K_COLLIDED] == 0
    assert K[1, lay.K_MIN_GAP] == K[0, lay.K_MIN_GAP]
    assert K[1, lay.K_HELD_TAMPERED] == 0


@pytest.mark.parametrize(("jump", "accepted"), [
    (1, True), (5, True), (8, True),  # a little ahead: the masquerade being modelled
    (10, False), (1000, False), (1_000_000, False),  # too far: rejected, no lockout
])
def test_masquerade_jump_beyond_the_window_is_rejected(jump: int, accepted: bool) -> None:
    """Forged messages sent 0.08 s after a genuine one and judged 0.01-0.04 s later: the
    window is then 8.9 to 9.2 numbers ahead of the held genuine one.
    """
    attack = _masquerade(jump, single=False)
    res = _run([Scenario(ENV, None, 0), Scenario(ENV, attack, 0)], LOSSLESS, 40.0)
    L = res.message_log(1)
    fab = L[L[:, lay.L_FABRICATED] == 1.0]
    genuine = L[L[:, lay.L_FABRICATED] == 0.0]
    assert len(fab) == 100
    if accepted:
        assert (fab[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
        assert res.metrics[1, lay.K_HELD_TAMPERED] * DEFAULT.dt_s > 9.9
        taken = genuine[genuine[:, lay.L_STATUS] == lay.ST_OLD_SEQ]
        assert len(taken) == 100 + jump - 1  # pre-empted, as before the window
    else:
        assert (fab[:, lay.L_STATUS] == lay.ST_SEQ_JUMP).all()
        np.testing.assert_array_equal(genuine, res.message_log(0))
        assert res.metrics[1, lay.K_HELD_TAMPERED] == 0
    # a small jump is judged as before the window; a larger one locked genuine messages out
    # until the genuine counter caught up with the forged one (beyond 30 s: for good)
    judged = _receiver_rows(L)
    old = _old_rule(judged)
    if accepted:
        np.testing.assert_array_equal(old, judged[:, lay.L_STATUS])
    else:
        is_genuine = judged[:, lay.L_FABRICATED] == 0.0
        after = is_genuine & (judged[:, lay.L_SEND] > T_ATTACK + 0.05)
        assert after.sum() == 299
        assert (old[is_genuine] == lay.ST_OLD_SEQ).sum() == min(99 + jump, 299)


# ------------------------------------------------------------------ benign drives


def test_benign_drives_accept_exactly_as_before() -> None:
    """60 s, 2 % loss, every environment and two seeds: no false rejection, none missed."""
    scenarios = [Scenario(e, None, seed) for e in ENVIRONMENTS.values() for seed in (0, 1)]
    res = _run(scenarios, DEFAULT, 60.0)
    total_lost = 0
    for b in range(len(scenarios)):
        L = res.message_log(b)
        lost = int((L[:, lay.L_STATUS] == lay.ST_LOST).sum())
        total_lost += lost
        judged = _receiver_rows(L)
        assert len(judged) + lost == len(L) == 600  # one message a period, 60 s
        assert (judged[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
        np.testing.assert_array_equal(_old_rule(judged), judged[:, lay.L_STATUS])
        assert res.metrics[b, lay.K_ACCEPTED] == 600 - lost
        assert res.metrics[b, lay.K_REJECTED] == 0
    # 48 x 600 messages at 2 %: 576 expected, binomial sd 24
    assert 576 - 100 < total_lost < 576 + 100


@pytest.mark.parametrize("rate_hz", [1.0, 3.0, 25.0, 100.0])
def test_benign_drives_at_other_v2v_rates_are_judged_as_before(rate_hz: float) -> None:
    """The window follows the configured rate (at 100 Hz latency reorders a few messages)."""
    world = WorldConfig(v2v=V2VConfig(rate_hz=rate_hz, latency_max_s=0.05))
    res = _run([Scenario(ENV, None, s) for s in (0, 1)], world, 60.0)
    for b in range(2):
        judged = _receiver_rows(res.message_log(b))
        np.testing.assert_array_equal(judged[:, lay.L_STATUS], _old_rule(judged))
        assert (judged[:, lay.L_STATUS] != lay.ST_SEQ_JUMP).all()


def test_a_long_silence_does_not_reject_the_genuine_stream() -> None:
    """20 s of jamming: the sender kept counting, the window grew with the elapsed time."""
    jam = AttackSpec.model_validate(dict(
        name="jam", operation="delivery_prevention", frequency="continuous",
        start_s=T_ATTACK, end_s=T_ATTACK + 20.0, mechanism="jamming"))
    res = _run([Scenario(ENV, jam, 0)], LOSSLESS, 40.0)
    L = res.message_log(0)
    judged = _receiver_rows(L)
    assert (L[:, lay.L_STATUS] == lay.ST_JAMMED).sum() == 200
    assert (judged[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    first_after = judged[judged[:, lay.L_SEND] > T_ATTACK + 20.0][0]
    last_before = judged[judged[:, lay.L_SEND] < T_ATTACK][-1]
    assert first_after[lay.L_SEQ] - last_before[lay.L_SEQ] == 201


# ------------------------------------------------------------------ sender restarts, world level


def _drive(world: WorldConfig, duration_s: float, at_s: float, new_seq: float
           ) -> tuple[np.ndarray, np.ndarray]:
    """Drive one benign scenario; at ``at_s`` the predecessor's counter is set to ``new_seq``
    (a reboot: 0, so its next message is number 1). Returns the ego's log and the metrics.
    """
    strategy = make_strategy("naive_cacc")
    scs = [Scenario(ENV, None, 0)]
    arr = build_batch(scs, world, duration_s, strategy.equilibrium_gap_m)
    dt = world.dt_s
    n_steps = int(round(duration_s / dt))
    L = np.zeros((1, sim._log_capacity(arr["A"], world, duration_s), lay.N_L))
    T = np.zeros((1, 0, lay.N_T))
    OBS, a_ext, fast = np.zeros((1, lay.N_O)), np.zeros(1), np.zeros(1)
    k_at = int(round(at_s / dt))
    for k0, k1 in ((0, k_at), (k_at, n_steps)):
        if k0 == k_at:
            arr["V"][0, world.ego - 1, lay.V_SEQ] = new_seq
        engine.advance(arr["P"], arr["A"], arr["V"], arr["Q"], L, arr["R"], arr["K"],
                       arr["S"], arr["keys"], arr["lead"], T, OBS, a_ext, fast, k0, k1, dt,
                       0, engine.LAW_CACC, engine.PHASE_BOTH)
    K = arr["K"][0]
    return L[0, : int(K[lay.K_LOG_N])], K


@pytest.mark.parametrize(("new_seq", "rejected_as"), [
    (0.0, lay.ST_OLD_SEQ),  # reboot: the counter starts again at 1
    (1e6, lay.ST_SEQ_JUMP),  # the counter really jumps ahead
    (2.0**52, lay.ST_SEQ_JUMP),  # beyond 2**53 a float64 counter no longer counts
])
def test_sender_restart_resynchronises_within_resync_run_messages(
        new_seq: float, rejected_as: int) -> None:
    L, K = _drive(LOSSLESS, 40.0, 20.01, new_seq)
    judged = _receiver_rows(L)
    after = judged[judged[:, lay.L_SEND] > 20.005]
    before = judged[judged[:, lay.L_SEND] < 20.005]
    assert (before[:, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    np.testing.assert_array_equal(after[: RUN - 1, lay.L_STATUS], rejected_as)
    assert (after[RUN - 1 :, lay.L_STATUS] == lay.ST_ACCEPTED).all()
    np.testing.assert_array_equal(after[:, lay.L_SEQ], new_seq + 1 + np.arange(len(after)))
    assert K[lay.K_REJECTED] == RUN - 1
    # held again within RESYNC_RUN periods of the restart (before: never)
    assert after[RUN - 1, lay.L_T] - 20.0 < RUN * PERIOD + 0.05
    if new_seq == 0.0:  # the rule before the window never accepted the rebooted sender
        old = _old_rule(judged)
        assert (old[judged[:, lay.L_SEND] > 20.005] == lay.ST_OLD_SEQ).all()


def test_sender_restart_with_losses_resynchronises() -> None:
    """Default 2 % loss; the restart is followed within RESYNC_RUN delivered messages."""
    for at_s in (15.01, 20.01, 25.01):
        L, K = _drive(DEFAULT, 40.0, at_s, 0.0)
        judged = _receiver_rows(L)
        after = judged[judged[:, lay.L_SEND] > at_s]
        assert (after[: RUN - 1, lay.L_STATUS] == lay.ST_OLD_SEQ).all()
        assert (after[RUN - 1 :, lay.L_STATUS] == lay.ST_ACCEPTED).all()
        assert K[lay.K_REJECTED] == RUN - 1


# ------------------------------------------------------------------ kernel level


def _rx(held_seq: float = 50.0, held_send: float = 4.98) -> dict[str, np.ndarray]:
    """Receiver 1 (the ego) holding genuine message ``held_seq`` (accel 0.5) sent at
    ``held_send`` (``held_seq`` 0: nothing held yet); its log is empty.
    """
    arr = build_batch([Scenario(ENV, None, 0)], DEFAULT, 30.0)
    arr["L"] = np.zeros((1, 64, lay.N_L))
    if held_seq > 0:
        V = arr["V"][0, 1]
        V[lay.V_HELD_SEQ], V[lay.V_HELD_SEND_T], V[lay.V_HELD_A] = held_seq, held_send, 0.5
    return arr


def _put(arr: dict[str, np.ndarray], arrive: float, send: float, seq: float,
         sender: float = 0.0, accel: float = 0.5, fabricated: float = 0.0) -> None:
    assert channel._enqueue(arr["Q"], arr["V"], 0, 1, float(arrive), float(send), float(seq),
                            float(sender), float(accel), 20.0, 0.4, 20.0, fabricated,
                            fabricated, fabricated)


def _take(arr: dict[str, np.ndarray], t: float, rate_hz: float | None = None) -> np.ndarray:
    if rate_hz is None:
        channel._deliver(arr["P"], arr["V"], arr["Q"], arr["L"], arr["K"], 0, 1, float(t), True)
    else:
        channel._deliver(arr["P"], arr["V"], arr["Q"], arr["L"], arr["K"], 0, 1, float(t), True,
                         float(rate_hz))
    return arr["L"][0, : int(arr["K"][0, lay.K_LOG_N])]


def _held(arr: dict[str, np.ndarray]) -> tuple[float, float]:
    V = arr["V"][0, 1]
    return float(V[lay.V_HELD_SEQ]), float(V[lay.V_HELD_A])


@pytest.mark.parametrize(("seq", "status"), [
    (2.0**63 - 1, lay.ST_SEQ_JUMP),  # rounds to 2**63 in float64
    (2.0**63, lay.ST_SEQ_JUMP),
    (2.0**64, lay.ST_SEQ_JUMP),
    (1.7976931348623157e308, lay.ST_SEQ_JUMP),
    (50.0 + 2.0**31, lay.ST_SEQ_JUMP),
    (50.0 + 1e6, lay.ST_SEQ_JUMP),
    (50.0 + 9.0, lay.ST_SEQ_JUMP),  # 0.02 s later: at most 0.2 + 8 ahead
    (50.0 + 8.0, lay.ST_ACCEPTED),
    (50.5, lay.ST_ACCEPTED),
    (50.0, lay.ST_OLD_SEQ),
    (5e-324, lay.ST_OLD_SEQ),  # subnormal
    (0.0, lay.ST_OLD_SEQ),
    (-0.0, lay.ST_OLD_SEQ),
    (-1.0, lay.ST_OLD_SEQ),
    (-1.7976931348623157e308, lay.ST_OLD_SEQ),
    (math.nan, lay.ST_NONFINITE),
    (math.inf, lay.ST_NONFINITE),
    (-math.inf, lay.ST_NONFINITE),
])
def test_one_forged_sequence_number_then_the_genuine_stream(seq: float, status: int) -> None:
    arr = _rx()
    _put(arr, 5.0, 4.99, seq, accel=-7.0, fabricated=1.0)
    L = _take(arr, 5.0)
    assert L[-1, lay.L_STATUS] == status
    np.testing.assert_array_equal(L[-1, lay.L_SEQ], seq)  # logged as sent, NaN included
    if status != lay.ST_ACCEPTED:
        assert _held(arr) == (50.0, 0.5)
    # the genuine stream goes on, and the receiver holds it again at once
    for i in range(1, 11):
        send = 4.98 + i * PERIOD
        _put(arr, send + 0.02, send, 50.0 + i, accel=0.1 * i)
        L = _take(arr, send + 0.02)
        if status == lay.ST_ACCEPTED and 50.0 + i <= seq:
            assert L[-1, lay.L_STATUS] == lay.ST_OLD_SEQ  # pre-empted, as intended
        else:
            assert L[-1, lay.L_STATUS] == lay.ST_ACCEPTED
            assert _held(arr) == (50.0 + i, pytest.approx(0.1 * i))
    assert _held(arr)[0] == 60.0
    assert arr["V"][0, 1, lay.V_HELD_TAMPERED] == 0.0


def test_the_window_grows_with_the_time_since_the_held_message() -> None:
    for ahead, status in ((28.0, lay.ST_ACCEPTED), (29.0, lay.ST_SEQ_JUMP)):
        arr = _rx(held_seq=10.0, held_send=1.0)
        # 2 s after the held message's send time: 2 s x 10 Hz + 8
        _put(arr, 3.0, 2.9, 10.0 + ahead)
        assert _take(arr, 3.0)[-1, lay.L_STATUS] == status
    # the rate the caller passes: at 1 Hz, 2 s + 8 = 10 ahead
    for ahead, status in ((10.0, lay.ST_ACCEPTED), (11.0, lay.ST_SEQ_JUMP)):
        arr = _rx(held_seq=10.0, held_send=1.0)
        _put(arr, 3.0, 2.9, 10.0 + ahead)
        assert _take(arr, 3.0, rate_hz=1.0)[-1, lay.L_STATUS] == status
    # before any message the base is number 0 at time 0
    arr = _rx(held_seq=0.0)
    _put(arr, 1.0, 0.99, 18.0)
    _put(arr, 1.001, 0.99, 19.0)
    L = _take(arr, 1.001)
    np.testing.assert_array_equal(L[:, lay.L_STATUS], [lay.ST_ACCEPTED, lay.ST_ACCEPTED])
    arr = _rx(held_seq=0.0)
    _put(arr, 1.0, 0.99, 18.5 + 1.0)
    assert _take(arr, 1.0)[-1, lay.L_STATUS] == lay.ST_SEQ_JUMP


def _stream(arr: dict[str, np.ndarray], t0: float, seqs: list[float], accel: float = 0.5,
            fabricated: float = 0.0, step: float = PERIOD) -> list[int]:
    """Send ``seqs`` one ``step`` apart from ``t0`` (20 ms latency); their statuses."""
    out = []
    for i, s in enumerate(seqs):
        send = t0 + i * step
        _put(arr, send + 0.02, send, s, accel=accel, fabricated=fabricated)
        out.append(int(_take(arr, send + 0.02)[-1, lay.L_STATUS]))
    return out


def test_restart_resynchronises_at_the_resync_run_th_message() -> None:
    arr = _rx(held_seq=500.0)
    st = _stream(arr, 5.08, [1.0, 2.0, 3.0, 4.0, 5.0], accel=1.5)
    assert st == [lay.ST_OLD_SEQ] * (RUN - 1) + [lay.ST_ACCEPTED] * (6 - RUN)
    assert _held(arr) == (5.0, 1.5)
    assert arr["V"][0, 1, lay.V_SEQ_RUN] == 0.0
    # gaps of a few lost messages still count as consecutive
    arr = _rx(held_seq=500.0)
    assert _stream(arr, 5.08, [1.0, 3.0, 7.0, 8.0]) == [lay.ST_OLD_SEQ] * 2 + [lay.ST_ACCEPTED] * 2
    # a gap beyond SEQ_SLACK starts a new run
    arr = _rx(held_seq=500.0)
    assert _stream(arr, 5.08, [1.0, 2.0, 2.0 + SLACK + 1, 12.0, 13.0]) == (
        [lay.ST_OLD_SEQ] * 4 + [lay.ST_ACCEPTED])
    # numbers that do not increase never make a run
    arr = _rx(held_seq=500.0)
    assert set(_stream(arr, 5.08, [7.0, 7.0, 7.0, 6.0, 5.0, 4.0])) == {lay.ST_OLD_SEQ}


def test_late_or_shadowed_numbers_just_below_the_held_one_never_resynchronise() -> None:
    """Within SEQ_SLACK below the held number the sender's own counting catches up."""
    arr = _rx(held_seq=500.0)
    st = _stream(arr, 5.08, [493.0, 494.0, 495.0, 496.0, 497.0, 498.0, 499.0, 500.0, 501.0])
    assert st == [lay.ST_OLD_SEQ] * 8 + [lay.ST_ACCEPTED]
    # more than SEQ_SLACK below is another counter: a run
    arr = _rx(held_seq=500.0)
    assert _stream(arr, 5.08, [489.0, 490.0, 491.0]) == [lay.ST_OLD_SEQ] * 2 + [lay.ST_ACCEPTED]
    arr = _rx(held_seq=500.0)
    assert _stream(arr, 5.08, [490.0, 491.0, 492.0]) == [lay.ST_OLD_SEQ] * 3


def test_an_accepted_message_ends_the_run() -> None:
    """A forged counter interleaved with the genuine stream is never adopted."""
    arr = _rx(held_seq=50.0)
    forged = 2.0**40
    statuses = []
    for i in range(1, 30):
        send = 4.98 + i * PERIOD
        _put(arr, send + 0.01, send, 50.0 + i)
        _put(arr, send + 0.06, send + 0.05, forged + i, accel=-8.0, fabricated=1.0)
        L = _take(arr, send + 0.06)
        statuses.append(L[-2:, lay.L_STATUS].tolist())
    assert statuses == [[lay.ST_ACCEPTED, lay.ST_SEQ_JUMP]] * 29
    assert _held(arr) == (79.0, 0.5)


def test_other_rejections_neither_count_nor_break_a_run() -> None:
    arr = _rx(held_seq=500.0)
    _put(arr, 5.30, 5.28, 1.0)  # restarted sender: a candidate, run of 1
    _put(arr, 5.32, 5.30, 2.0, sender=3.0)  # wrong sender
    _put(arr, 5.34, 4.70, 2.0)  # stale (0.64 s old)
    _put(arr, 5.36, 5.34, 2.0, accel=math.nan)  # non-finite
    _put(arr, 5.40, 5.38, 2.0)  # run of 2
    L = _take(arr, 5.40)
    np.testing.assert_array_equal(L[:, lay.L_STATUS], [
        lay.ST_OLD_SEQ, lay.ST_WRONG_SENDER, lay.ST_OLD_SEQ, lay.ST_NONFINITE, lay.ST_OLD_SEQ])
    assert _held(arr)[0] == 500.0
    assert arr["V"][0, 1, lay.V_SEQ_RUN] == 2.0
    assert _stream(arr, 5.48, [3.0]) == [lay.ST_ACCEPTED]
    assert _held(arr)[0] == 3.0


def test_a_planted_base_is_shaken_off_by_the_genuine_stream() -> None:
    """A burst of RESYNC_RUN consecutive forged numbers far ahead of the genuine ones is
    adopted (it looks like a restart); the genuine stream takes the base back within
    RESYNC_RUN of its messages once the burst is over (before the window: never).
    """
    arr = _rx(held_seq=50.0)
    big = 2.0**52  # consecutive integers are still exact in float64 here
    st = _stream(arr, 4.99, [big, big + 1, big + 2], accel=-8.0, fabricated=1.0, step=0.002)
    assert st == [lay.ST_SEQ_JUMP] * (RUN - 1) + [lay.ST_ACCEPTED]
    assert _held(arr) == (big + 2, -8.0)
    st = _stream(arr, 5.08, [51.0, 52.0, 53.0, 54.0], accel=0.3)
    assert st == [lay.ST_OLD_SEQ] * (RUN - 1) + [lay.ST_ACCEPTED] * (5 - RUN)
    assert _held(arr) == (54.0, 0.3)
    assert arr["V"][0, 1, lay.V_HELD_TAMPERED] == 0.0


def test_seq_jump_status_is_named() -> None:
    assert lay.STATUS_NAMES[lay.ST_SEQ_JUMP] == "rejected_seq_jump"
    codes = [v for k, v in vars(lay).items() if k.startswith("ST_")]
    assert len(codes) == len(set(codes)) == len(lay.STATUS_NAMES)
    assert lay.ST_SEQ_JUMP < lay.ST_LOST  # a receiver status, not a drop on the way
