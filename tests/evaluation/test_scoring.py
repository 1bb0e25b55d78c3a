"""Detection scoring on hand-made message logs and per-step arrays."""

from __future__ import annotations

import numpy as np
import pytest

from raccon.evaluation.scoring import (
    attack_windows,
    detection_latency,
    is_impactful,
    pooled_detection,
    score_delivery_prevention,
    score_messages,
    score_run,
)
from raccon.world import layout as lay


def make_log(rows: list[tuple[int, bool, int]]) -> np.ndarray:
    """Message log rows (seq, tampered, status)."""
    log = np.zeros((len(rows), lay.N_L))
    for i, (seq, tampered, status) in enumerate(rows):
        log[i, lay.L_SEQ] = seq
        log[i, lay.L_SEND] = 0.1 * seq
        log[i, lay.L_T] = 0.1 * seq + 0.02
        log[i, lay.L_TAMPERED] = float(tampered)
        log[i, lay.L_STATUS] = status
    return log


ACC = lay.ST_ACCEPTED


def test_message_held_over_several_steps_flagged_once_counts_once() -> None:
    log = make_log([(1, False, ACC), (2, True, ACC), (3, False, ACC)])
    held = np.array([1, 1, 1, 2, 2, 2, 2, 3, 3, 3])
    flag = np.array([0, 0, 0, 0, 1, 0, 0, 0, 0, 0], bool)
    s = score_messages(log, held, flag)
    assert (s["tp"], s["fp"], s["fn"], s["tn"]) == (1, 0, 0, 2)
    assert s["precision"] == 1.0 and s["recall"] == 1.0 and s["f1"] == 1.0
    assert s["false_positive_pct"] == 0.0
    assert s["n_messages"] == 3 and s["n_unheld"] == 0
    # flagged at every step it was held: still one true positive
    flag2 = held == 2
    s2 = score_messages(log, held, flag2)
    assert s2["tp"] == 1 and s2["fp"] == 0 and s2["flagged_steps"] == 4


def test_unheld_message_is_excluded_and_counted() -> None:
    # seq 3 (tampered) arrives and is superseded by seq 4 before any control step holds it
    log = make_log([(1, False, ACC), (2, True, ACC), (3, True, ACC), (4, False, ACC)])
    held = np.array([1, 1, 2, 2, 4, 4])
    flag = np.array([0, 0, 0, 0, 1, 0], bool)
    s = score_messages(log, held, flag)
    assert s["n_messages"] == 3
    assert s["n_unheld"] == 1 and s["n_unheld_tampered"] == 1
    assert (s["tp"], s["fp"], s["fn"], s["tn"]) == (0, 1, 1, 1)
    assert s["precision"] == 0.0 and s["recall"] == 0.0 and s["f1"] == 0.0
    assert s["false_positive_pct"] == pytest.approx(50.0)


def test_rejected_and_dropped_messages_are_not_scored() -> None:
    log = make_log([(1, False, ACC), (2, True, lay.ST_OLD_SEQ), (3, True, lay.ST_JAMMED),
                    (4, True, ACC)])
    held = np.array([1, 1, 4, 4])
    flag = np.array([0, 0, 1, 1], bool)
    s = score_messages(log, held, flag)
    assert s["n_messages"] == 2 and s["n_unheld"] == 0
    assert (s["tp"], s["tn"]) == (1, 1)


def test_all_negative_run_gives_fp_pct_and_no_recall() -> None:
    log = make_log([(i, False, ACC) for i in range(1, 11)])
    held = np.repeat(np.arange(1, 11), 10)
    flag = np.zeros(100, bool)
    flag[[5, 15, 16]] = True  # messages 1 and 2 flagged
    s = score_messages(log, held, flag)
    assert s["recall"] is None and s["f1"] is None
    assert s["precision"] == 0.0
    assert s["false_positive_pct"] == pytest.approx(20.0)
    # no flags at all: precision undefined too, FP% zero
    s0 = score_messages(log, held, np.zeros(100, bool))
    assert s0["precision"] is None and s0["recall"] is None
    assert s0["false_positive_pct"] == 0.0


def test_no_flags_with_positives_gives_zero_recall() -> None:
    log = make_log([(1, True, ACC), (2, False, ACC)])
    s = score_messages(log, np.array([1, 2]), np.zeros(2, bool))
    assert s["precision"] is None and s["recall"] == 0.0 and s["f1"] == 0.0


def test_flags_before_any_message_are_unmatched() -> None:
    log = make_log([(1, False, ACC)])
    s = score_messages(log, np.array([0, 0, 1]), np.array([1, 0, 0], bool))
    assert s["flagged_steps_unmatched"] == 1 and s["fp"] == 0 and s["tn"] == 1


def test_empty_log() -> None:
    s = score_messages(np.zeros((0, lay.N_L)), np.zeros(5), np.zeros(5, bool))
    assert s["n_messages"] == 0 and s["false_positive_pct"] is None and s["recall"] is None


def test_length_mismatch_raises() -> None:
    with pytest.raises(ValueError, match="differ in length"):
        score_messages(make_log([(1, False, ACC)]), np.array([1, 1]), np.zeros(3, bool))


def test_attack_windows() -> None:
    w = np.array([0, 1, 1, 0, 0, 1, 0, 1, 1, 1], bool)
    assert attack_windows(w) == [(1, 3), (5, 6), (7, 10)]
    assert attack_windows(np.zeros(4, bool)) == []
    assert attack_windows(np.ones(3, bool)) == [(0, 3)]
    assert attack_windows(np.zeros(0, bool)) == []


def test_detection_latency_math() -> None:
    dt = 0.01
    w = np.zeros(100, bool)
    w[10:30] = True
    w[50:60] = True
    w[80:90] = True
    alarm = np.zeros(100, bool)
    alarm[5] = True  # before the first window: ignored
    alarm[14] = True  # window 1: 4 steps late
    alarm[20] = True
    alarm[62] = True  # after window 2 closed: missed without grace
    alarm[80] = True  # window 3: at once
    r = detection_latency(w, alarm, dt)
    assert r["windows"] == 3 and r["detected"] == 2 and r["missed"] == 1
    assert r["latencies_s"] == pytest.approx([0.04, 0.0])
    assert r["latency_s"] == pytest.approx(0.02)
    assert r["max_latency_s"] == pytest.approx(0.04)
    g = detection_latency(w, alarm, dt, grace_s=0.05)
    assert g["detected"] == 3 and g["latencies_s"][1] == pytest.approx(0.12)
    none = detection_latency(w, np.zeros(100, bool), dt)
    assert none["latency_s"] is None and none["missed"] == 3


def test_score_delivery_prevention_windows() -> None:
    dt = 0.1
    w = np.zeros(60, bool)
    w[10:25] = True  # 1.5 s outage
    w[40:55] = True
    no_comm = np.zeros(60, bool)
    no_comm[15:26] = True  # staleness: no_comm 0.5 s into the first window
    flag = np.zeros(60, bool)
    flag[43] = True  # an anomaly in the second window
    flag[0] = True  # a false alarm outside any window
    s = score_delivery_prevention(w, no_comm, flag, dt)
    assert s["windows"] == 2 and s["detected"] == 2 and s["recall"] == 1.0
    assert s["latency_s"] == pytest.approx((0.5 + 0.3) / 2)
    assert s["precision"] is None and s["f1"] is None
    assert s["detected_by_no_comm"] == 1 and s["detected_by_flag"] == 1
    assert s["false_positive_pct"] == pytest.approx(100 / 30)
    missed = score_delivery_prevention(w, np.zeros(60, bool), np.zeros(60, bool), dt)
    assert missed["recall"] == 0.0 and missed["latency_s"] is None


def test_score_run_dispatch_and_pooling() -> None:
    dt = 0.1
    log = make_log([(1, False, ACC), (2, True, ACC), (3, True, ACC), (4, False, ACC)])
    held = np.array([1, 1, 2, 2, 3, 3, 4, 4])
    window = np.array([0, 0, 1, 1, 1, 1, 0, 0], bool)
    flag = np.array([0, 0, 0, 1, 0, 0, 0, 0], bool)
    no_comm = np.zeros(8, bool)
    r = score_run(log, held, flag, no_comm, window, dt, "mutation")
    assert r["unit"] == "message"
    assert (r["tp"], r["fn"], r["tn"]) == (1, 1, 2)
    assert r["recall"] == 0.5 and r["precision"] == 1.0
    assert r["latency_s"] == pytest.approx(0.1)
    for key in ("precision", "recall", "f1", "false_positive_pct", "latency_s"):
        assert key in r
    dp = score_run(log, held, flag, window, window, dt, "delivery_prevention")
    assert dp["unit"] == "window" and dp["precision"] is None and dp["recall"] == 1.0
    benign = score_run(make_log([(1, False, ACC), (2, False, ACC)]), np.array([1, 1, 2, 2]),
                       np.array([0, 1, 0, 0], bool), np.zeros(4, bool), np.zeros(4, bool), dt,
                       None)
    assert benign["recall"] is None and benign["false_positive_pct"] == 50.0
    assert benign["latency_s"] is None

    pooled = pooled_detection([r, benign, None])
    assert (pooled["tp"], pooled["fp"], pooled["fn"], pooled["tn"]) == (1, 1, 1, 3)
    assert pooled["precision"] == 0.5 and pooled["recall"] == 0.5
    assert pooled["false_positive_pct"] == pytest.approx(25.0)
    assert pooled["n_runs"] == 2 and pooled["latency_s"] == pytest.approx(0.1)
    # pooling sums counts (not the mean of per-run rates)
    a = {"tp": 9, "fp": 1, "fn": 0, "tn": 90}
    b = {"tp": 0, "fp": 0, "fn": 10, "tn": 0}
    p = pooled_detection([a, b])
    assert p["recall"] == pytest.approx(9 / 19) and p["precision"] == pytest.approx(0.9)
    pdp = pooled_detection([dp, dp])
    assert pdp["unit"] == "window" and pdp["recall"] == 1.0 and pdp["windows"] == 2


def _run(min_s: float | None = 0.58, below: float = 0.0, band: float = 85.0,
         above: float = 15.0, collision: bool = False) -> dict:
    return {"env": "highway-day-clear", "seed": 0, "strategy": "naive_cacc",
            "collision": collision,
            "thw": {"below_pct": below, "band_pct": band, "above_pct": above, "min_s": min_s,
                    "max_s": 0.97, "mean_s": 0.7}}


def test_is_impactful_thresholds() -> None:
    benign = _run()
    assert not is_impactful(_run(), benign)
    assert not is_impactful(_run(min_s=0.57), benign)  # 0.01 s
    assert is_impactful(_run(min_s=0.56), benign)  # 0.02 s (float noise tolerated)
    assert is_impactful(_run(min_s=0.60), benign)
    assert not is_impactful(_run(band=85.9, above=14.1), benign)  # 0.9 points
    assert is_impactful(_run(band=84.0, above=16.0), benign)  # 1 point
    assert is_impactful(_run(below=1.0, band=84.0), benign)
    assert is_impactful(_run(collision=True), benign)
    assert is_impactful(_run(min_s=None), benign)
    assert not is_impactful(_run(min_s=None), _run(min_s=None))
    other = dict(_run(), seed=1)
    with pytest.raises(ValueError, match="seed"):
        is_impactful(other, benign)


def test_scoring_joins_a_simulated_log_and_trace() -> None:
    """The trace's held sequence numbers match the message log's (an oracle detector that
    flags exactly the steps holding a tampered message scores perfectly)."""
    from raccon.attacks.spec import builtin_campaign
    from raccon.world.environments import ENVIRONMENTS
    from raccon.world.simulation import Scenario, simulate
    from raccon.world.strategies import make_strategy

    env = next(iter(ENVIRONMENTS.values()))
    attack = next(a for a in builtin_campaign("paper-collision").attacks
                  if a.frequency == "cluster")
    res = simulate([Scenario(env, attack, 0)], make_strategy("naive_cacc"), duration_s=60.0,
                   record_traces=True, trace_dt_s=0.01, log_messages=True)
    tr = res.trace(0)
    flag = tr[:, lay.T_HELD_TAMPERED] > 0.5
    window = tr[:, lay.T_ATTACK] > 0.5
    r = score_run(res.message_log(0), tr[:, lay.T_HELD_SEQ], flag, tr[:, lay.T_NO_COMM] > 0.5,
                  window, 0.01, attack.operation)
    assert r["tp"] > 0 and r["fp"] == 0 and r["fn"] == 0
    assert r["precision"] == 1.0 and r["recall"] == 1.0
    assert r["windows"] == 2 and r["detected"] == 2 and r["latency_s"] < 0.2


def test_goals_pool_every_detected_windows_latency_for_median_and_p95() -> None:
    """The median and 95th-percentile latency are over attack windows, pooled across runs
    (a run with many quickly detected windows counts each), not over per-run means."""
    from raccon.evaluation.evaluate import goals

    def run(attack: str, strategy: str, lat: list[float] | None) -> dict:
        r = {"attack": attack, "strategy": strategy, "env": "e", "seed": 1, "lead": "g",
             "suite": "s", "collision": False, "impactful": lat is not None,
             "thw": {"below_pct": 0.0, "above_pct": 0.0}}
        if lat is not None:
            r["detection"] = {"tp": 9, "fp": 0, "fn": 1, "tn": 0, "latency_s":
                              sum(lat) / len(lat), "latencies_s": lat}
        return r

    runs = [run("benign", "naive_cacc", None),
            run("a1", "raccon", [0.1] * 19 + [3.0]), run("a2", "raccon", [5.0])]
    g = goals(runs)["raccon"]
    assert g["detected_windows"] == 21
    assert g["median_latency_s"] == pytest.approx(0.1)
    assert g["p95_latency_s"] == pytest.approx(3.0)
    assert g["mean_latency_s"] == pytest.approx((0.245 + 5.0) / 2)  # the per-run mean, kept


def test_goals_also_measure_efficiency_against_the_strategys_own_benign_run() -> None:
    """Where the guard keeps a longer headway than CACC's (a low-friction road), an attacked
    run is also compared with the strategy's own benign run."""
    from raccon.evaluation.evaluate import goals

    def run(attack: str, strategy: str, above: float) -> dict:
        return {"attack": attack, "strategy": strategy, "env": "snow", "seed": 1,
                "lead": "g", "suite": "s", "collision": False, "impactful": False,
                "thw": {"below_pct": 0.0, "above_pct": above}}

    runs = [run("benign", "naive_cacc", 37.0), run("benign", "raccon", 40.0),
            run("a1", "raccon", 41.0), run("a2", "raccon", 43.5)]
    g = goals(runs)["raccon"]
    assert g["runs_above_075_off_by_more_than_2pts"] == 3  # vs benign CACC, benign included
    assert g["attacked_runs_above_075_own_benign_plus_2pts"] == 1  # only a2
