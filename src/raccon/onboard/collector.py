"""Data Collector: what happened on board, as Parquet batches ready for the fleet service.

Batch format (``DATA_COLLECTOR_SCHEMA``; version 1 described here, then what 2 to 4 added):
one Parquet file per batch,
named ``<batch_id>.parquet``, with the columns of :data:`COLUMNS` (float32 unless noted) and
file metadata ``raccon.batch_id`` (UUID4), ``raccon.vehicle_id``, ``raccon.env``,
``raccon.start_utc`` (ISO 8601, UTC, wall-clock start of the batch), ``raccon.model_version``
and ``raccon.schema_version``. Rows are control steps in time order.

Version 2 (``raccon.dc/2``) adds what off-board retraining replays through the feature
pipeline: the ego's own acceleration, whether a new radar sample arrived, and the sequence
number of the held V2V message (version 1 lacked them, so its logs could not be retrained on).
Version 3 (``raccon.dc/3``) adds ``sensor_fault``: a radar or own-motion reading the
runtime refused as non-finite or physically absurd (it then drove on its filter's estimate).
Version 4 (``raccon.dc/4``) adds what RACCON v2 decides beyond the Comparator: ``msg_check``
(which Message Checker test, if any, judged the message) and ``guard_lag_s`` (the actuator
lag the stopping guard used: the ego's own, identified on board).
A drive is cut into batches of at most ``max_rows`` rows (one minute at 100 Hz by default) so
that an upload is small and a failed one is retried alone.

The collector keeps a preallocated buffer per vehicle (no allocation on the control path);
:meth:`DataCollector.flush` writes what it holds.
"""

from __future__ import annotations

import datetime as _dt
import os
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

DATA_COLLECTOR_SCHEMA = "raccon.dc/4"
#: rows of one batch file unless the caller asks otherwise (60 s at 100 Hz)
MAX_BATCH_ROWS = 6000
#: column -> (dtype, description)
COLUMNS: dict[str, tuple[str, str]] = {
    "time_s": ("float64", "time since the start of the drive (s)"),
    "v2v_accel_mps2": ("float32", "COMP input: held V2V acceleration"),
    "speed_p_mps": ("float32", "COMP input: radar preceding speed"),
    "speed_e_mps": ("float32", "COMP input: own speed"),
    "gap_m": ("float32", "COMP input: radar gap"),
    "accel_e_mps2": ("float32", "own acceleration (IMU)"),
    "radar_new": ("bool", "a new radar sample arrived this step"),
    "v2v_seq": ("int64", "sequence number of the held V2V message (0: none yet)"),
    "comp_accel_mps2": ("float32", "COMP output on the received V2V value"),
    "pred_accel_mps2": ("float32", "Predictor output"),
    "anomaly": ("bool", "anomaly flag: the Comparator's, or the Message Checker's (a message "
                        "impossible or inconsistent with the radar)"),
    "no_comm": ("bool", "no fresh V2V message"),
    "mode": ("int8", "0 normal CACC, 1 mitigation"),
    "choice": ("int8", "0 CACC, 1 corrected CACC, 2 Response Estimator, 3 ACC fallback, "
                       "4 emergency braking"),
    "sensor_fault": ("bool", "a sensor reading was refused as non-finite or absurd"),
    "applied_accel_mps2": ("float32", "acceleration command sent to the ACM"),
    "msg_check": ("int8", "the Message Checker's verdict: 0 none, 1 impossible (beyond the "
                          "road's friction, or no number), 2 inconsistent with the radar"),
    "guard_lag_s": ("float32", "the actuator lag the stopping guard used (s; identified on "
                               "board; 0 where no guard ran: degrade-to-ACC, raccon_paper)"),
}
#: the columns version 4 added (a ``raccon.dc/3`` batch lacks them)
DC4_COLUMNS = ("msg_check", "guard_lag_s")


def arrow_schema() -> pa.Schema:
    return pa.schema([pa.field(k, pa.from_numpy_dtype(np.dtype(t)),
                               metadata={"description": d}) for k, (t, d) in COLUMNS.items()])


class DataCollector:
    """Ring-free append buffer of ``capacity`` steps for each of ``batch_size`` vehicles."""

    def __init__(self, batch_size: int, capacity: int, vehicle_ids: list[str],
                 envs: list[str], model_version: str,
                 start_utc: _dt.datetime | None = None) -> None:
        if len(vehicle_ids) != batch_size or len(envs) != batch_size:
            raise ValueError("one vehicle id and one environment per row")
        self.capacity = capacity
        self.vehicle_ids = vehicle_ids
        self.envs = envs
        self.model_version = model_version
        self.buf_ = {k: np.zeros((capacity, batch_size), dtype=t) for k, (t, _) in COLUMNS.items()}
        self.n_ = 0
        self.start_utc_ = start_utc or _dt.datetime.now(_dt.UTC)
        self.dropped_ = 0

    def append(self, **cols: np.ndarray) -> None:
        """Record one control step (every column of :data:`COLUMNS`)."""
        if self.n_ >= self.capacity:
            self.dropped_ += 1
            return
        i = self.n_
        buf = self.buf_
        for k, v in cols.items():
            buf[k][i] = v
        self.n_ = i + 1

    def flush(self, out_dir: Path, max_rows: int = MAX_BATCH_ROWS) -> list[Path]:
        """Write what was recorded as batch files of at most ``max_rows`` rows per vehicle
        (each written to a hidden temporary file, then renamed); empty the buffer."""
        if max_rows < 1:
            raise ValueError("max_rows must be >= 1")
        out_dir.mkdir(parents=True, exist_ok=True)
        paths = []
        n = self.n_
        dt = None
        if n > 1:
            dt = float(self.buf_["time_s"][1, 0] - self.buf_["time_s"][0, 0])
        for j, vid in enumerate(self.vehicle_ids):
            for lo in range(0, n, max_rows):
                hi = min(n, lo + max_rows)
                batch_id = str(uuid.uuid4())
                start = self.start_utc_ + _dt.timedelta(seconds=(dt or 0.0) * lo)
                table = pa.table({k: self.buf_[k][lo:hi, j] for k in COLUMNS},
                                 schema=arrow_schema())
                table = table.replace_schema_metadata({
                    "raccon.batch_id": batch_id,
                    "raccon.vehicle_id": vid,
                    "raccon.env": self.envs[j],
                    "raccon.start_utc": start.isoformat(),
                    "raccon.model_version": self.model_version,
                    "raccon.schema_version": DATA_COLLECTOR_SCHEMA,
                })
                tmp = out_dir / f".{batch_id}.parquet.tmp"
                with open(tmp, "wb") as f:  # durable before it is visible (a power loss)
                    pq.write_table(table, f)
                    f.flush()
                    os.fsync(f.fileno())
                final = out_dir / f"{batch_id}.parquet"
                tmp.replace(final)
                paths.append(final)
        self.n_ = 0
        self.start_utc_ = _dt.datetime.now(_dt.UTC)
        return paths
