"""Validation of an uploaded Data Collector batch (schema ``raccon.dc/4``) before it is stored.

The service trusts nothing in an upload: the bytes must be one Parquet file no larger than the
size limit, with exactly the columns of its schema version (:data:`SCHEMA_COLUMNS`: ``raccon.dc/4``,
whose are :data:`raccon.onboard.collector.COLUMNS`, or the earlier ``raccon.dc/3`` and
``raccon.dc/2``) and their
types, the file metadata the collector writes (batch id and vehicle id matching the request,
a known environment, an ISO 8601 UTC start), a bounded number of rows, finite values inside
physically plausible ranges (:data:`RANGES`), and time strictly increasing at a plausible
control rate. Any failure raises :class:`BatchInvalid` with one message that names the
problem; nothing is written.
"""

from __future__ import annotations

import io
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raccon.onboard.collector import COLUMNS, DATA_COLLECTOR_SCHEMA, DC4_COLUMNS
from raccon.world.environments import ENVIRONMENTS

#: default upload size limit (a one-minute batch at 100 Hz is about 0.3 MB)
MAX_BATCH_BYTES = 8 << 20
#: most rows in one batch (15 minutes at 100 Hz)
MAX_BATCH_ROWS = 90_000
#: column -> (low, high), inclusive; wide enough for attacked V2V values, narrow enough to
#: catch unit errors and garbage
#: the schemas the service stores, with their columns: a vehicle that still runs an earlier
#: Data Collector (raccon.dc/3, without ``msg_check`` and ``guard_lag_s``; raccon.dc/2, also
#: without ``sensor_fault``) keeps uploading; retraining reads only columns all have
_DC3 = {k: v for k, v in COLUMNS.items() if k not in DC4_COLUMNS}
SCHEMA_COLUMNS: dict[str, dict[str, tuple[str, str]]] = {
    DATA_COLLECTOR_SCHEMA: COLUMNS,
    "raccon.dc/3": _DC3,
    "raccon.dc/2": {k: v for k, v in _DC3.items() if k != "sensor_fault"},
}

RANGES: dict[str, tuple[float, float]] = {
    "time_s": (0.0, 1e7),
    "v2v_accel_mps2": (-100.0, 100.0),
    "speed_p_mps": (-5.0, 90.0),
    "speed_e_mps": (-5.0, 90.0),
    "gap_m": (-10.0, 1000.0),
    "accel_e_mps2": (-30.0, 30.0),
    "v2v_seq": (0, 2**53),
    "comp_accel_mps2": (-100.0, 100.0),
    "pred_accel_mps2": (-100.0, 100.0),
    "mode": (0, 1),
    "choice": (0, 4),
    "msg_check": (0, 2),
    "guard_lag_s": (0.0, 5.0),
    "applied_accel_mps2": (-30.0, 30.0),
}
#: plausible years of a batch's start
START_RANGE = (2000, 2200)
#: the control step must be within this range (s)
DT_RANGE = (1e-3, 1.0)
REQUIRED_META = ("raccon.batch_id", "raccon.vehicle_id", "raccon.env", "raccon.start_utc",
                 "raccon.model_version", "raccon.schema_version")


class BatchInvalid(ValueError):
    """An upload that is not a valid Data Collector batch; the message says why."""


@dataclass(frozen=True)
class BatchInfo:
    batch_id: str
    vehicle_id: str
    env: str
    start_utc: str
    day: str
    model_version: str
    rows: int
    flagged_rows: int


def is_canonical_uuid(value: str) -> bool:
    """``value`` is a UUID written the one way ``str(uuid.UUID(...))`` writes it (so that one
    batch cannot be stored under several spellings of its id)."""
    try:
        return len(value) == 36 and str(uuid.UUID(value)) == value
    except ValueError:
        return False


def parse_start(value: str) -> datetime:
    try:
        t = datetime.fromisoformat(value)
        if t.tzinfo is None:
            raise BatchInvalid(f"raccon.start_utc {value!r} has no time zone (UTC expected)")
        t = t.astimezone(UTC)
    except (ValueError, OverflowError):
        raise BatchInvalid(f"raccon.start_utc {value!r} is not an ISO 8601 time") from None
    if not START_RANGE[0] <= t.year <= START_RANGE[1]:
        raise BatchInvalid(f"raccon.start_utc {value!r} is outside the years "
                           f"{START_RANGE[0]}-{START_RANGE[1]}")
    return t


def validate_batch(data: bytes, vehicle_id: str, batch_id: str,
                   max_bytes: int = MAX_BATCH_BYTES, max_rows: int = MAX_BATCH_ROWS) -> BatchInfo:
    """Check an upload of ``vehicle_id`` under ``batch_id``; returns what the service records."""
    if len(data) > max_bytes:
        raise BatchInvalid(f"batch is {len(data)} bytes, over the limit of {max_bytes}")
    if not is_canonical_uuid(batch_id):
        raise BatchInvalid(f"batch id {batch_id[:80]!r} is not a UUID in canonical form "
                           "(36 lowercase characters, as str(uuid.uuid4()) writes it)")
    if len(data) < 12 or data[:4] != b"PAR1" or data[-4:] != b"PAR1":
        raise BatchInvalid("not a Parquet file (missing PAR1 magic bytes: truncated or "
                           "another format)")
    try:
        pf = pq.ParquetFile(io.BytesIO(data))
        n_rows = pf.metadata.num_rows
        schema = pf.schema_arrow
    except (pa.ArrowException, OSError, ValueError) as err:
        raise BatchInvalid(f"unreadable Parquet file: {err}") from None
    if n_rows > max_rows:
        raise BatchInvalid(f"batch has {n_rows} rows, over the limit of {max_rows}")
    meta = {k.decode("utf-8", "replace"): v.decode("utf-8", "replace")
            for k, v in (schema.metadata or {}).items()}
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise BatchInvalid(f"file metadata lacks {', '.join(missing)}")
    version = meta["raccon.schema_version"]
    if version not in SCHEMA_COLUMNS:
        raise BatchInvalid(f"schema {version!r} is not one of "
                           f"{', '.join(repr(v) for v in SCHEMA_COLUMNS)}")
    columns = SCHEMA_COLUMNS[version]
    if meta["raccon.batch_id"] != batch_id:
        raise BatchInvalid(f"file says batch {meta['raccon.batch_id']!r}, uploaded as "
                           f"{batch_id!r}")
    if meta["raccon.vehicle_id"] != vehicle_id:
        raise BatchInvalid(f"file says vehicle {meta['raccon.vehicle_id']!r}, uploaded by "
                           f"{vehicle_id!r}")
    env = meta["raccon.env"]
    if env not in ENVIRONMENTS:
        raise BatchInvalid(f"unknown environment {env!r}")
    model_version = meta["raccon.model_version"]
    if not 0 < len(model_version) <= 64:
        raise BatchInvalid("raccon.model_version must be 1-64 characters")
    start = parse_start(meta["raccon.start_utc"])
    # the schema is checked before any data is decoded (a hostile file may hide a huge column)
    names = schema.names
    if names != list(columns):
        extra = sorted(set(names) - set(columns))
        lack = [c for c in columns if c not in names]
        raise BatchInvalid("columns differ from the Data Collector schema"
                           + (f"; missing {', '.join(lack)}" if lack else "")
                           + (f"; unexpected {', '.join(extra)}" if extra else "")
                           + ("; wrong order" if not lack and not extra else ""))
    for name, (dtype, _) in columns.items():
        want = pa.from_numpy_dtype(np.dtype(dtype))
        if schema.field(name).type != want:
            raise BatchInvalid(f"column {name} is {schema.field(name).type}, expected {want}")
    if n_rows == 0:
        raise BatchInvalid("batch has no rows")
    try:
        table = pf.read(columns=list(columns))
    except (pa.ArrowException, OSError, ValueError) as err:
        raise BatchInvalid(f"unreadable Parquet file: {err}") from None
    if table.num_rows != n_rows:
        raise BatchInvalid(f"file metadata says {n_rows} rows, its data holds {table.num_rows}")
    for name in columns:
        col = table.column(name)
        if col.null_count:
            raise BatchInvalid(f"column {name} has {col.null_count} null values")
        if name not in RANGES:
            continue
        arr = col.to_numpy()
        if arr.dtype.kind == "f":
            bad = ~np.isfinite(arr)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise BatchInvalid(f"column {name} has {int(bad.sum())} non-finite values "
                                   f"(first at row {i}: {arr[i]!r})")
        lo, hi = RANGES[name]
        out = (arr < lo) | (arr > hi)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise BatchInvalid(f"column {name} has {int(out.sum())} values outside "
                               f"[{lo:g}, {hi:g}] (first at row {i}: {arr[i]!r})")
    t = table.column("time_s").to_numpy()
    if n_rows > 1:
        steps = np.diff(t)
        if (steps <= 0).any():
            raise BatchInvalid(f"time_s is not strictly increasing (row "
                               f"{int(np.flatnonzero(steps <= 0)[0]) + 1})")
        if not DT_RANGE[0] <= float(np.median(steps)) <= DT_RANGE[1]:
            raise BatchInvalid(f"control step {float(np.median(steps)):g} s is outside "
                               f"[{DT_RANGE[0]:g}, {DT_RANGE[1]:g}] s")
    flagged = int(np.count_nonzero(table.column("anomaly").to_numpy(zero_copy_only=False)))
    return BatchInfo(batch_id=batch_id, vehicle_id=vehicle_id, env=env,
                     start_utc=start.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
                     day=start.strftime("%Y-%m-%d"), model_version=model_version,
                     rows=int(n_rows), flagged_rows=flagged)
