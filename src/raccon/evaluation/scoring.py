"""Detection scoring: how well a detector's per-step output matches the attack's ground truth.

Pure numpy functions; nothing here runs a simulation. A detector under test produces, per
scenario and control step ``k``:

* ``flag[k]``: it raised an anomaly at step ``k``;
* ``no_comm[k]``: it saw no (fresh) V2V communication at step ``k``;
* ``held_seq[k]``: the sequence number of the V2V message it held (used) at step ``k``
  (0 = none yet);

and the scenario's attack window indicator ``window[k]`` is true while the attack is active.
Ground truth for message-level scoring comes from the ego's message log
(:meth:`raccon.world.simulation.BatchResult.message_log`, columns ``L_*`` of
:mod:`raccon.world.layout`): the accepted messages (``ST_ACCEPTED``) with their sequence
number ``L_SEQ`` and the tampered flag ``L_TAMPERED``.

Two units of scoring:

* **messages** (mutation and fabrication attacks, :func:`score_messages`): an accepted message
  is *flagged* when the detector flagged at least one control step while it was the held
  message; positives are the tampered messages. A message that was never held at any step
  (superseded by a newer one between two control steps) cannot be judged and is left out
  (``n_unheld``).
* **windows** (delivery prevention, :func:`score_delivery_prevention`): an attack window is
  detected when ``no_comm`` or an anomaly was raised inside it.

Rates that are undefined are ``None``: recall (and F1) without positives, precision without
any flagged message, the false positive rate without negatives, the latency without any
detected window.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from raccon.world import layout as lay

IMPACT_MIN_THW_S = 0.02
IMPACT_BAND_PCT = 1.0
_BANDS = ("below_pct", "band_pct", "above_pct")


# ------------------------------------------------------------------------ helpers
def _bool(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional (one value per control step), "
                         f"got shape {a.shape}")
    return a.astype(bool)


def _same_length(**arrays: np.ndarray) -> int:
    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError("per-step arrays differ in length: "
                         + ", ".join(f"{k}={n}" for k, n in lengths.items()))
    return next(iter(lengths.values()))


def _ratio(num: float, den: float) -> float | None:
    return float(num / den) if den > 0 else None


def _rates(tp: int, fp: int, fn: int, tn: int) -> dict[str, float | None]:
    """Precision, recall, F1 and false positive % from a confusion matrix."""
    positives = tp + fn
    negatives = fp + tn
    precision = _ratio(tp, tp + fp)
    recall = _ratio(tp, positives)
    f1 = _ratio(2 * tp, 2 * tp + fp + fn) if positives > 0 else None
    fp_pct = _ratio(100.0 * fp, negatives)
    return {"precision": precision, "recall": recall, "f1": f1, "false_positive_pct": fp_pct}


# ------------------------------------------------------------------------ messages
def score_messages(log: np.ndarray, held_seq: np.ndarray, flag: np.ndarray) -> dict[str, Any]:
    """Message-level confusion matrix of a detector against the ego's message log.

    ``log`` is the message log of one scenario (rows of ``L_*`` columns); only accepted
    messages count. ``held_seq[k]`` is the sequence number held at control step ``k`` and
    ``flag[k]`` the detector's anomaly flag. An accepted message is flagged when any step that
    held it was flagged (a message held for several steps and flagged at one or more of them
    counts once). Messages never held are excluded from the matrix and counted in
    ``n_unheld`` (``n_unheld_tampered`` of them tampered).

    Returns ``tp, fp, fn, tn, precision, recall, f1, false_positive_pct`` (fp / negatives *
    100), ``n_messages`` (scored), ``n_positives``, ``n_negatives``, ``n_unheld``,
    ``n_unheld_tampered``, ``flagged_steps`` and ``flagged_steps_unmatched`` (flagged steps
    whose held sequence number is no accepted message of the log, e.g. ``held_seq == 0``).
    """
    flag = _bool(flag, "flag")
    held = np.rint(np.asarray(held_seq, dtype=np.float64)).astype(np.int64)
    if held.ndim != 1:
        raise ValueError(f"held_seq must be one-dimensional, got shape {held.shape}")
    _same_length(held_seq=held, flag=flag)
    log = np.asarray(log, dtype=np.float64)
    if log.ndim != 2 or (log.size and log.shape[1] < lay.N_L):
        raise ValueError(f"log must be a 2-D message log with {lay.N_L} columns, "
                         f"got shape {log.shape}")
    if log.size:
        acc = log[log[:, lay.L_STATUS] == lay.ST_ACCEPTED]
    else:
        acc = np.zeros((0, lay.N_L))
    seqs = np.rint(acc[:, lay.L_SEQ]).astype(np.int64)
    tampered = acc[:, lay.L_TAMPERED] > 0.5
    # the receiver accepts strictly increasing sequence numbers, but be safe: one entry per
    # sequence number, tampered if any accepted copy was
    useq, inv = np.unique(seqs, return_inverse=True)
    utamp = np.zeros(len(useq), dtype=bool)
    np.logical_or.at(utamp, inv, tampered)

    was_held = np.isin(useq, held[held > 0])
    was_flagged = np.isin(useq, held[flag & (held > 0)])
    scored_t = utamp[was_held]
    scored_f = was_flagged[was_held]
    tp = int(np.sum(scored_t & scored_f))
    fn = int(np.sum(scored_t & ~scored_f))
    fp = int(np.sum(~scored_t & scored_f))
    tn = int(np.sum(~scored_t & ~scored_f))
    unmatched = int(np.sum(flag & ~np.isin(held, useq)))
    out: dict[str, Any] = {"unit": "message", "tp": tp, "fp": fp, "fn": fn, "tn": tn}
    out.update(_rates(tp, fp, fn, tn))
    out.update({
        "n_messages": tp + fp + fn + tn,
        "n_positives": tp + fn,
        "n_negatives": fp + tn,
        "n_unheld": int(np.sum(~was_held)),
        "n_unheld_tampered": int(np.sum(utamp & ~was_held)),
        "flagged_steps": int(np.sum(flag)),
        "flagged_steps_unmatched": unmatched,
    })
    return out


# ------------------------------------------------------------------------ windows
def attack_windows(window: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs of ``window`` as ``(k_start, k_end)`` with ``k_end`` exclusive."""
    w = _bool(window, "window").astype(np.int8)
    if w.size == 0:
        return []
    d = np.diff(np.concatenate(([0], w, [0])))
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1)
    return [(int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def detection_latency(window: np.ndarray, alarm: np.ndarray, dt_s: float,
                      grace_s: float = 0.0) -> dict[str, Any]:
    """Delay from each attack window's start to the first alarm inside it.

    A window ``[k_start, k_end)`` is detected when ``alarm`` is raised at a step in
    ``[k_start, k_end + grace)`` (``grace_s`` extends the window, by default not at all, e.g.
    for a discrete attack whose tampered message is held after its one-period window closes;
    the extension stops at the next window). Returns ``windows``, ``detected``, ``missed``,
    ``latency_s`` (mean over detected windows, ``None`` when none), ``max_latency_s`` and
    ``latencies_s`` (one per detected window, in order).
    """
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s must be positive, got {dt_s!r}")
    if grace_s < 0:
        raise ValueError(f"grace_s must be >= 0, got {grace_s!r}")
    w = _bool(window, "window")
    a = _bool(alarm, "alarm")
    n = _same_length(window=w, alarm=a)
    wins = attack_windows(w)
    grace = int(round(grace_s / dt_s))
    lat: list[float] = []
    for i, (s, e) in enumerate(wins):
        stop = min(e + grace, n)
        if i + 1 < len(wins):
            stop = min(stop, wins[i + 1][0])
        hits = np.flatnonzero(a[s:stop])
        if hits.size:
            lat.append(float(hits[0]) * dt_s)
    return {
        "windows": len(wins),
        "detected": len(lat),
        "missed": len(wins) - len(lat),
        "latency_s": float(np.mean(lat)) if lat else None,
        "max_latency_s": float(np.max(lat)) if lat else None,
        "latencies_s": lat,
    }


def score_delivery_prevention(window: np.ndarray, no_comm: np.ndarray, flag: np.ndarray,
                              dt_s: float, grace_s: float = 0.0) -> dict[str, Any]:
    """Window-level scoring of a delivery prevention attack.

    A window counts as detected when ``no_comm`` or an anomaly ``flag`` was raised inside it.
    Returns ``recall`` (detected / windows, ``None`` without windows), ``latency_s`` (mean delay
    to the first alarm), ``precision`` and ``f1`` (``None``: undefined per window),
    ``false_positive_pct`` (% of steps outside every window with an anomaly flag; ``no_comm``
    is an observation, not a claim, and is not counted), the counts, and how many windows
    ``no_comm`` alone and ``flag`` alone would have caught.
    """
    w = _bool(window, "window")
    nc = _bool(no_comm, "no_comm")
    f = _bool(flag, "flag")
    _same_length(window=w, no_comm=nc, flag=f)
    lat = detection_latency(w, nc | f, dt_s, grace_s)
    by_nc = detection_latency(w, nc, dt_s, grace_s)["detected"]
    by_flag = detection_latency(w, f, dt_s, grace_s)["detected"]
    outside = ~w
    steps_out = int(np.sum(outside))
    flag_out = int(np.sum(f & outside))
    return {
        "unit": "window",
        "precision": None,
        "recall": _ratio(lat["detected"], lat["windows"]),
        "f1": None,
        "false_positive_pct": _ratio(100.0 * flag_out, steps_out),
        "latency_s": lat["latency_s"],
        "max_latency_s": lat["max_latency_s"],
        "windows": lat["windows"],
        "detected": lat["detected"],
        "missed": lat["missed"],
        "detected_by_no_comm": by_nc,
        "detected_by_flag": by_flag,
        "flag_steps_outside": flag_out,
        "steps_outside": steps_out,
    }


# ------------------------------------------------------------------------ runs
def score_run(log: np.ndarray, held_seq: np.ndarray, flag: np.ndarray, no_comm: np.ndarray,
              window: np.ndarray, dt_s: float, operation: str | None,
              grace_s: float = 0.0) -> dict[str, Any]:
    """The ``detection`` object of a run: precision, recall, f1, false_positive_pct,
    latency_s (and ``latencies_s``, one per detected attack window), plus the counts they
    come from.

    ``operation == "delivery_prevention"`` is scored over attack windows
    (:func:`score_delivery_prevention`; precision ``None``); anything else (mutation,
    fabrication, or ``None`` for a benign run) over accepted messages (:func:`score_messages`),
    with the latency taken over the attack windows with ``alarm = flag``.
    """
    if operation == "delivery_prevention":
        return score_delivery_prevention(window, no_comm, flag, dt_s, grace_s)
    out = score_messages(log, held_seq, flag)
    f = _bool(flag, "flag")
    w = _bool(window, "window")
    _same_length(window=w, flag=f, no_comm=_bool(no_comm, "no_comm"))
    lat = detection_latency(w, f, dt_s, grace_s)
    out.update({
        "latency_s": lat["latency_s"],
        "max_latency_s": lat["max_latency_s"],
        "latencies_s": lat["latencies_s"],
        "windows": lat["windows"],
        "detected": lat["detected"],
        "missed": lat["missed"],
    })
    return out


def pooled_detection(scores: Iterable[Mapping[str, Any] | None]) -> dict[str, Any]:
    """Pool score dicts (of :func:`score_run`, :func:`score_messages` or
    :func:`score_delivery_prevention`) by summing their counts before computing rates.

    Message scores pool ``tp, fp, fn, tn`` into precision, recall, F1 and FP %. Window scores
    pool ``windows, detected`` into the recall (when no message score is present) and their
    out-of-window flag steps into FP %. The latency is the mean over every detected window
    (each run's mean weighted by its ``detected``). ``n_runs`` counts the inputs; ``None``
    entries (runs without a detector) are skipped.
    """
    tp = fp = fn = tn = 0
    windows = detected = 0
    flag_out = steps_out = 0
    lat_sum = 0.0
    lat_n = 0
    n_msg = n_win = 0
    n_unheld = 0
    for s in scores:
        if s is None:
            continue
        unit = s.get("unit", "message" if "tp" in s else "window")
        if unit == "message":
            n_msg += 1
            tp += int(s.get("tp", 0))
            fp += int(s.get("fp", 0))
            fn += int(s.get("fn", 0))
            tn += int(s.get("tn", 0))
            n_unheld += int(s.get("n_unheld", 0))
        else:
            n_win += 1
            flag_out += int(s.get("flag_steps_outside", 0))
            steps_out += int(s.get("steps_outside", 0))
        windows += int(s.get("windows", 0))
        d = int(s.get("detected", 0))
        detected += d
        if s.get("latency_s") is not None and d > 0:
            lat_sum += float(s["latency_s"]) * d
            lat_n += d
    out: dict[str, Any]
    if n_msg:
        out = {"unit": "message" if not n_win else "mixed"}
        out.update(_rates(tp, fp, fn, tn))
    else:
        out = {"unit": "window", "precision": None,
               "recall": _ratio(detected, windows), "f1": None,
               "false_positive_pct": _ratio(100.0 * flag_out, steps_out)}
    out.update({
        "latency_s": lat_sum / lat_n if lat_n else None,
        "tp": tp, "fp": fp, "fn": fn, "tn": tn,
        "n_messages": tp + fp + fn + tn,
        "n_unheld": n_unheld,
        "windows": windows, "detected": detected, "missed": windows - detected,
        "window_recall": _ratio(detected, windows),
        "n_runs": n_msg + n_win,
    })
    return out


# ------------------------------------------------------------------------ impact
def _thw(run: Mapping[str, Any]) -> Mapping[str, Any]:
    thw = run.get("thw")
    if not isinstance(thw, Mapping):
        raise ValueError("a run dict needs a 'thw' mapping (see raccon.metrics.summary)")
    return thw


def is_impactful(attacked_run: Mapping[str, Any], benign_run: Mapping[str, Any], *,
                 min_thw_s: float = IMPACT_MIN_THW_S,
                 band_pct: float = IMPACT_BAND_PCT) -> bool:
    """Does the attack have a perceptible effect on the (undefended) ego?

    Compare runs of the same environment, seed and strategy (``naive_cacc`` for the impact
    check): impactful when the attacked run collides, or its minimum THW moves by at least
    ``min_thw_s`` (0.02 s), or any THW band (``below_pct``, ``band_pct``, ``above_pct``) moves
    by at least ``band_pct`` (1 point). A THW value present in one run and missing (``None``)
    in the other counts as a change. Raises ``ValueError`` when the runs name different
    environments, seeds or strategies.
    """
    for key in ("env", "seed", "strategy"):
        if key in attacked_run and key in benign_run and attacked_run[key] != benign_run[key]:
            raise ValueError(f"runs differ in {key}: {attacked_run[key]!r} vs "
                             f"{benign_run[key]!r}; compare runs of the same env, seed and "
                             "strategy")
    if attacked_run.get("collision"):
        return True
    a, b = _thw(attacked_run), _thw(benign_run)

    def moved(x: Any, y: Any, tol: float) -> bool:
        if x is None or y is None:
            return (x is None) != (y is None)
        fx, fy = float(x), float(y)
        if math.isnan(fx) or math.isnan(fy):
            return math.isnan(fx) != math.isnan(fy)
        return abs(fx - fy) >= tol - 1e-9

    if moved(a.get("min_s"), b.get("min_s"), min_thw_s):
        return True
    return any(moved(a.get(k), b.get(k), band_pct) for k in _BANDS)
