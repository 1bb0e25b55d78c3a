"""Comparator semantics and threshold calibration on benign data (paper section IV-B).

The Comparator on board implements exactly what this module computes, streaming:

* at control step ``t`` the residual is ``r_t = |a_E^C(t) - a_E^pred(t)|`` (m/s^2);
* step ``t`` is **flagged** iff ``r_s > thr`` for every one of the last ``m`` steps
  ``s = t-m+1 .. t`` (``m = persistence_steps``) of the same contiguous drive; the first
  ``m - 1`` steps of a drive are never flagged (not enough history). Streaming, this is a
  counter of consecutive exceedances that flags when it reaches ``m``;
* a V2V **message** (its sequence number ``v2v_seq`` within one environment's drive; ``0``
  means no message held yet and is ignored) is flagged iff any step while it was held is
  flagged. (The on-board runtime also suppresses flags while no fresh message is held,
  ``no_comm``; in benign data that never happens while ``v2v_seq != 0``.)

Message-level false positives are what a benign driver experiences: one flag per wrongly
distrusted message. :func:`calibrate_threshold` picks, per environment, the smallest threshold
whose benign message-level false-positive rate is at most the target and multiplies it by a
safety margin.

Because ``r_s > thr`` for all ``s`` in the window iff ``min_s r_s > thr``, a message is flagged
iff its *score* (the largest windowed minimum of the residual over the steps it was held) is
above ``thr``. The FP rate is therefore a non-increasing step function of ``thr`` that jumps
only at message scores, and its smallest admissible threshold is an order statistic of the
scores: exactly where a bisection over the candidate values would end, without a grid.
"""

from __future__ import annotations

import numpy as np

#: calibrated thresholds are multiplied by this (benign data never covers every condition)
SAFETY_MARGIN = 1.1
#: the smallest threshold a table may hold (m/s^2); keeps it positive on degenerate data
MIN_THRESHOLD_MPS2 = 1e-6
METHOD = "raccon-trainval-message-fp"
#: the data set's splits the thresholds are calibrated on. The ``val`` split alone (10 %:
#: 90 s of a 15-minute environment) gave per-environment thresholds from 0.24 to 0.90 m/s^2
#: whose benign false positives in new drives reached 16 % of steps (highway-night-snowy:
#: its 3 validation blocks were calmer than its drives); the ``train`` and ``val`` rows
#: (12 minutes) keep every environment at or below 0.50 % of the steps of new benign drives
#: and 0.68 % of the messages of the built-in suites (README). The networks barely fit
#: their training rows (on average the thresholds the train rows give are 1.07 and 1.17
#: times the test rows', trusted and paper; per environment 0.54 to 1.85), and the test
#: rows stay out of the calibration (the adaptive references read every row).
CALIBRATION_SPLITS = ("train", "val")


def _check(residual: np.ndarray, persistence: int) -> np.ndarray:
    r = np.asarray(residual, float)
    if r.ndim != 1:
        raise ValueError("residual must be one contiguous 1-D sequence")
    if persistence < 1:
        raise ValueError(f"persistence_steps must be >= 1, got {persistence}")
    return r


def persistent_residual(residual: np.ndarray, persistence: int) -> np.ndarray:
    """Windowed minimum ``min(r_{t-m+1..t})`` (m/s^2); ``-inf`` for the first ``m-1`` steps.

    Step ``t`` is flagged at threshold ``thr`` iff this value is ``> thr``.
    """
    r = _check(residual, persistence)
    out = np.full(r.shape, -np.inf)
    if r.size >= persistence:
        windows = np.lib.stride_tricks.sliding_window_view(r, persistence)
        out[persistence - 1:] = windows.min(axis=1)
    return out


def step_flags(residual: np.ndarray, thr: float, persistence: int) -> np.ndarray:
    """Flags of a contiguous residual sequence: ``r_s > thr`` for all of the last ``m`` steps."""
    r = _check(residual, persistence)
    exceed = (r > thr).astype(np.int64)
    counts = np.concatenate([[0], np.cumsum(exceed)])
    flags = np.zeros(r.shape, bool)
    if r.size >= persistence:
        flags[persistence - 1:] = (counts[persistence:] - counts[:-persistence]) == persistence
    return flags


def _held(residual: np.ndarray, held_seq: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    seq = np.asarray(held_seq)
    if seq.shape != np.shape(residual):
        raise ValueError("held_seq must have one entry per residual step")
    keep = seq != 0
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != seq.shape:
            raise ValueError("mask must have one entry per residual step")
        keep &= m
    return keep


def message_scores(residual: np.ndarray, held_seq: np.ndarray, persistence: int,
                   mask: np.ndarray | None = None) -> np.ndarray:
    """Per message (sorted by sequence number): the largest persistent residual while held.

    A message is flagged at ``thr`` iff its score is ``> thr``. ``mask`` restricts which steps
    count (e.g. the ``val`` rows), while the persistence window still runs over the whole
    contiguous sequence, as it does on board.
    """
    p = persistent_residual(residual, persistence)
    keep = _held(p, held_seq, mask)
    seq = np.asarray(held_seq)[keep]
    if seq.size == 0:
        return np.empty(0)
    ids, inverse = np.unique(seq, return_inverse=True)
    scores = np.full(ids.size, -np.inf)
    np.maximum.at(scores, inverse, p[keep])
    return scores


def message_fp_pct(residual: np.ndarray, held_seq: np.ndarray, thr: float, persistence: int,
                   mask: np.ndarray | None = None) -> float:
    """Percentage of the held messages (``v2v_seq != 0``) with at least one flagged step.

    On benign data every flagged message is a false positive. ``nan`` if no message is held.
    """
    flags = step_flags(residual, thr, persistence)
    keep = _held(flags, held_seq, mask)
    seq = np.asarray(held_seq)
    held = np.unique(seq[keep])
    if held.size == 0:
        return float("nan")
    flagged = np.unique(seq[keep & flags])
    return 100.0 * flagged.size / held.size


def calibrate_threshold(residual: np.ndarray, held_seq: np.ndarray, target_fp_pct: float,
                        persistence: int, mask: np.ndarray | None = None,
                        margin: float = SAFETY_MARGIN) -> float:
    """Threshold (m/s^2) for one environment from its benign residuals.

    Rule: with ``N`` held messages, at most ``k = floor(target_fp_pct / 100 * N)`` may be
    flagged. The smallest threshold that achieves it is the ``(k+1)``-th largest message score
    (:func:`message_scores`): any lower threshold flags ``k+1`` messages. The result is that
    value times ``margin`` (1.1), floored at :data:`MIN_THRESHOLD_MPS2`. Its benign
    message-level FP rate is therefore ``<= target_fp_pct`` (the margin only lowers it), and it
    is non-increasing in ``target_fp_pct`` and non-increasing in ``persistence``.
    """
    if not 0.0 <= target_fp_pct < 100.0:
        raise ValueError(f"target_fp_pct must be in [0, 100), got {target_fp_pct}")
    if margin < 1.0:
        raise ValueError("the safety margin must be >= 1")
    scores = message_scores(residual, held_seq, persistence, mask)
    if scores.size == 0:
        raise ValueError("no held V2V message to calibrate on")
    k = int(np.floor(target_fp_pct / 100.0 * scores.size + 1e-9))
    base = float(np.sort(scores)[::-1][k]) if k < scores.size else 0.0
    if not np.isfinite(base):
        base = 0.0
    return max(base * margin, MIN_THRESHOLD_MPS2)
