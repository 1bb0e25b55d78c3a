"""A simulated drive of one RACCON vehicle whose Data Collector keeps its logs.

The vehicle runs the installed bundle (``models_dir`` is a synced models directory or a plain
``raccon train`` bundle, see :func:`raccon.vehicle.sync.current_bundle_dir`) in the world the
bundle was trained for (its recorded world parameters). Without attacks it makes one benign
trip; with a campaign, one trip per attack (the vehicle cannot tell which). The Data Collector
writes its batches into ``logs_dir`` (one file per minute of driving, ready for
``raccon vehicle upload``). Trips are labelled by a wall-clock start (``start_utc``); trip k
starts ``k x minutes`` after it.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from raccon.attacks.spec import Campaign
from raccon.evaluation.campaign import summarize_batch
from raccon.ids import check_id
from raccon.onboard.bundle import load_bundle
from raccon.onboard.collector import MAX_BATCH_ROWS
from raccon.onboard.strategy import RacconStrategy
from raccon.vehicle.sync import current_bundle_dir
from raccon.world.environments import get_environment
from raccon.world.simulation import Scenario, simulate


@dataclass(frozen=True)
class DriveResult:
    model_version: str
    bundle_dir: Path
    batches: list[Path]
    runs: list[dict[str, Any]]
    #: ground truth the vehicle does not have (for measuring the fleet's defences): per batch
    #: file name and row, how far the held V2V acceleration is from what P really sent
    #: (m/s^2; 0 for genuine messages and before the first one)
    forgery_mps2: dict[str, np.ndarray]


def drive(models_dir: Path, env: str, logs_dir: Path, vehicle_id: str, *,
          minutes: float = 5.0, campaign: Campaign | None = None, seed: int = 0,
          start_utc: datetime | None = None, batch_rows: int = MAX_BATCH_ROWS) -> DriveResult:
    """Drive, write the Data Collector batches, and return run summaries."""
    check_id("vehicle", vehicle_id)
    if not minutes > 0:
        raise ValueError("minutes must be positive")
    bundle_dir = current_bundle_dir(Path(models_dir))
    bundle = load_bundle(bundle_dir)
    world = bundle.world  # the nominal world it was trained for
    environment = get_environment(env)
    attacks = [None] if campaign is None else list(campaign.attacks)
    scenarios = [Scenario(environment, a, seed + i) for i, a in enumerate(attacks)]
    t0 = start_utc or datetime.now(UTC)
    batches: list[Path] = []
    runs: list[dict[str, Any]] = []
    truth: dict[str, np.ndarray] = {}
    for i, sc in enumerate(scenarios):  # one trip after the other, each with its own clock
        strat = RacconStrategy(bundle, collect_as=[vehicle_id], record=False,
                               collect_start_utc=t0 + timedelta(minutes=minutes * i))
        res = simulate([sc], strat, world, duration_s=minutes * 60.0,
                       log_messages=sc.attack is not None)
        coll = strat.collector_
        assert coll is not None
        seq = coll.buf_["v2v_seq"][:coll.n_, 0]
        forged = _forgery(res.message_log(0), seq) if sc.attack is not None else np.zeros(
            len(seq))
        written = coll.flush(Path(logs_dir), max_rows=batch_rows)
        for j, path in enumerate(written):
            truth[path.name] = forged[j * batch_rows:(j + 1) * batch_rows]
        batches.extend(written)
        runs.append(summarize_batch(res)[0])
    return DriveResult(bundle.version, bundle_dir, batches, runs, truth)


def _forgery(messages: np.ndarray, held_seq: np.ndarray) -> np.ndarray:
    """Per row, |reported - true acceleration| of the held message if it was forged."""
    from raccon.world import layout as lay

    fake = (messages[:, lay.L_TAMPERED] > 0.5) | (messages[:, lay.L_FABRICATED] > 0.5)
    dev = np.where(fake, np.abs(messages[:, lay.L_ACCEL] - messages[:, lay.L_TRUE_A]), 0.0)
    by_seq: dict[int, float] = {}
    for s, d in zip(messages[:, lay.L_SEQ].astype(np.int64), dev, strict=True):
        by_seq[int(s)] = max(by_seq.get(int(s), 0.0), float(d))
    return np.array([by_seq.get(int(s), 0.0) for s in held_seq])
