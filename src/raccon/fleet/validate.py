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

Decoding is where a hostile file attacks memory: a Parquet page says how large it is once
decompressed, and a 1 MB page can say 1 GiB and mean it (the footer's sizes can lie, and the
page is decompressed before its values are counted). The server therefore decodes in worker
processes whose data segment is capped (:class:`IsolatedValidator`, ``RLIMIT_DATA``): a
batch that needs more than :data:`MAX_DECODE_BYTES` fails to allocate there and is refused,
and the server's own memory never sees it. The file metadata (key-value pairs) is capped
too (:data:`MAX_FILE_METADATA_BYTES`): a vehicle cannot pad small batches with it.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import multiprocessing
import os
import resource
import signal
import threading
import time
import uuid
from concurrent.futures import CancelledError, Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raccon.onboard.collector import COLUMNS, DATA_COLLECTOR_SCHEMA, DC4_COLUMNS
from raccon.world.environments import ENVIRONMENTS

#: default upload size limit (a one-minute batch at 100 Hz is about 0.3 MB)
MAX_BATCH_BYTES = 8 << 20
#: most rows in one batch (15 minutes at 100 Hz)
MAX_BATCH_ROWS = 90_000
#: most bytes of file metadata (key-value pairs) in one batch; the collector writes < 1 KB
MAX_FILE_METADATA_BYTES = 16 << 10
#: most memory decoding one batch may take in a validation worker, beyond the worker's own
#: (a 90,000-row batch, the largest, passes with 64 MiB; a bomb just under the cap is
#: decompressed in full, which costs CPU: the lower the cap, the less)
MAX_DECODE_BYTES = 96 << 20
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
    """Check an upload of ``vehicle_id`` under ``batch_id``; returns what the service records.
    (In this process: the server calls it through :class:`IsolatedValidator`.)"""
    if len(data) > max_bytes:
        raise BatchInvalid(f"batch is {len(data)} bytes, over the limit of {max_bytes}")
    if not is_canonical_uuid(batch_id):
        raise BatchInvalid(f"batch id {batch_id[:80]!r} is not a UUID in canonical form "
                           "(36 lowercase characters, as str(uuid.uuid4()) writes it)")
    if len(data) < 12 or data[:4] != b"PAR1" or data[-4:] != b"PAR1":
        raise BatchInvalid("not a Parquet file (missing PAR1 magic bytes: truncated or "
                           "another format)")
    try:
        # the footer's strings and lists bounded before they are parsed
        pf = pq.ParquetFile(io.BytesIO(data), thrift_string_size_limit=MAX_FILE_METADATA_BYTES,
                            thrift_container_size_limit=4096)
        n_rows = pf.metadata.num_rows
        schema = pf.schema_arrow
    except pa.ArrowMemoryError as err:
        raise _bomb(err) from None
    except (pa.ArrowException, OSError, ValueError) as err:
        if "Exceeded size limit" in str(err):
            raise BatchInvalid(f"the file's metadata holds a string or a list over the limit "
                               f"({MAX_FILE_METADATA_BYTES} bytes, 4096 items)") from None
        raise BatchInvalid(f"unreadable Parquet file: {err}") from None
    if n_rows > max_rows:
        raise BatchInvalid(f"batch has {n_rows} rows, over the limit of {max_rows}")
    raw_meta = schema.metadata or {}
    meta_bytes = sum(len(k) + len(v) for k, v in raw_meta.items())
    if meta_bytes > MAX_FILE_METADATA_BYTES:
        raise BatchInvalid(f"file metadata is {meta_bytes} bytes, over the limit of "
                           f"{MAX_FILE_METADATA_BYTES}")
    meta = {k.decode("utf-8", "replace"): v.decode("utf-8", "replace")
            for k, v in raw_meta.items()}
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
        table = pf.read(columns=list(columns), use_threads=False)
    except pa.ArrowMemoryError as err:
        raise _bomb(err) from None
    except MemoryError as err:
        raise _bomb(err) from None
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


def _bomb(err: BaseException) -> BatchInvalid:
    return BatchInvalid(f"decoding the batch needs more memory than a batch may take "
                        f"({MAX_DECODE_BYTES >> 20} MiB; a decompression bomb?): {err}")


# ------------------------------------------------------------------ isolated decoding
def _vm_data_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmData:"):
                return int(line.split()[1]) * 1024
    raise OSError("no VmData in /proc/self/status")


def _cap_worker(decode_bytes: int) -> None:
    """A validation worker: one thread for Arrow (a thread's stack would count against the
    cap), then its data segment capped at what it holds now plus ``decode_bytes``."""
    if pa.default_memory_pool().backend_name != "system":
        raise RuntimeError("a validation worker must allocate with the system allocator "
                           "(ARROW_DEFAULT_MEMORY_POOL=system)")
    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)
    validate_batch(_WARM[1], "warm-up", _WARM[0])  # the decoders' own memory, before the cap
    cap = _vm_data_bytes() + decode_bytes
    resource.setrlimit(resource.RLIMIT_DATA, (cap, cap))


def _validate_capped(data: bytes, vehicle_id: str, batch_id: str, max_bytes: int,
                     max_rows: int) -> BatchInfo:
    try:
        return validate_batch(data, vehicle_id, batch_id, max_bytes, max_rows)
    except MemoryError as err:  # anywhere in the checks (numpy's arrays, Python's own)
        raise _bomb(err) from None


def _warm_batch() -> tuple[str, bytes]:
    """A small valid batch, decoded once by each worker before its cap is set."""
    from raccon.fleet.local import synthetic_batch

    return synthetic_batch("warm-up", rows=100)


_WARM: tuple[str, bytes] = ("", b"")


class ValidatorUnavailable(RuntimeError):
    """The validation workers could not judge a batch (they did not answer in time, died
    under it twice, or could not be started): not a verdict on the batch, so the vehicle
    keeps it and sends it again later. ``strike`` says the batch may be to blame (it was in
    the workers that died or hung): the server counts it against the vehicle."""

    def __init__(self, message: str, strike: bool = False) -> None:
        super().__init__(message)
        self.strike = strike


_ENV_LOCK = threading.Lock()  # the environment is the process's: one lane sets it at a time


_ARROW_POOL_ENV = "ARROW_DEFAULT_MEMORY_POOL"


class IsolatedValidator:
    """:func:`validate_batch` in worker processes with a capped data segment.

    ``workers`` processes (spawned: the server has threads), each capped at its own memory
    plus ``decode_bytes`` (``RLIMIT_DATA``), so a batch that needs more fails to allocate in
    its worker and is refused (:class:`BatchInvalid`). The workers allocate with the
    system's malloc, which asks the kernel for what it needs and so meets the cap (Arrow's
    default allocator reserves large arenas up front, inside which a bomb would fit
    unnoticed); only they see that setting.

    A worker that dies (killed by the system, a crash) takes the batches in it along: each is
    tried once more in a new pool. Workers that die twice under a batch, or do not answer
    within ``timeout_s`` (then killed), give :class:`ValidatorUnavailable` with a strike: the
    vehicle keeps the batch and sends it again, and the server counts the strike against it
    (an honest batch that met a hostile one is not lost, a hostile vehicle is throttled).
    After ``workers x tasks_per_worker`` batches the pool is replaced by a new one, which
    gives back what an allocator kept (the cap bounds it meanwhile). Not
    ``max_tasks_per_child``: in Python 3.11 a pool that replaces its workers that way can
    hang when batches arrive as a worker exits (``bench/fleet_hostile.py`` met it).
    """

    def __init__(self, workers: int = 2, decode_bytes: int = MAX_DECODE_BYTES,
                 tasks_per_worker: int = 2000, timeout_s: float = 120.0,
                 nice: int = 0) -> None:
        self.workers, self.decode_bytes, self.tasks = workers, decode_bytes, tasks_per_worker
        self.nice = nice  # added to the workers' niceness: a lower CPU priority
        self.timeout_s = timeout_s
        self._pool: ProcessPoolExecutor | None = None
        self._done = 0  # batches given to the current pool
        self._lock = threading.Lock()

    def _new_pool(self) -> ProcessPoolExecutor:
        """A pool whose workers are all started now, with the system allocator set in their
        environment only (this process's is put back)."""
        global _WARM
        if not _WARM[0]:
            _WARM = _warm_batch()
        pool: ProcessPoolExecutor | None = None
        try:
            with _ENV_LOCK:
                old = os.environ.get(_ARROW_POOL_ENV)
                os.environ[_ARROW_POOL_ENV] = "system"
                try:
                    pool = ProcessPoolExecutor(
                        self.workers, mp_context=multiprocessing.get_context("spawn"),
                        initializer=_init_worker,
                        initargs=(self.decode_bytes, _WARM, self.nice))
                    # each submit finds no worker idle and starts one, here, now (none is
                    # started later: workers are never replaced one by one)
                    started = [pool.submit(time.sleep, 0.2) for _ in range(self.workers)]
                finally:
                    if old is None:
                        os.environ.pop(_ARROW_POOL_ENV, None)
                    else:
                        os.environ[_ARROW_POOL_ENV] = old
            for f in started:
                f.result(timeout=self.timeout_s)
        except Exception as err:
            if pool is not None:
                _kill(pool)
            raise ValidatorUnavailable(f"the validation workers did not start: "
                                       f"{type(err).__name__}: {err}") from None
        return pool

    def _submit(self, *args: Any) -> tuple[ProcessPoolExecutor, Future[BatchInfo]]:
        with self._lock:
            if self._pool is not None and self._done >= self.workers * self.tasks:
                self._pool.shutdown(wait=False)  # it finishes its batches, then its workers go
                self._pool = None
            if self._pool is None:
                self._pool, self._done = self._new_pool(), 0
            self._done += 1
            pool = self._pool
            try:
                return pool, pool.submit(_validate_capped, *args)
            except BrokenProcessPool:  # it broke since the last batch: a future that says so
                broken: Future[BatchInfo] = Future()
                broken.set_exception(BrokenProcessPool("a worker died"))
                return pool, broken

    def _discard(self, pool: ProcessPoolExecutor, kill: bool = False) -> None:
        with self._lock:
            if self._pool is pool:
                self._pool = None
        if kill:  # hung workers: stop them, their CPU and memory with them
            _kill(pool)
        else:
            pool.shutdown(wait=False)

    def __call__(self, data: bytes, vehicle_id: str, batch_id: str,
                 max_bytes: int = MAX_BATCH_BYTES, max_rows: int = MAX_BATCH_ROWS
                 ) -> BatchInfo:
        for _ in range(2):
            pool, future = self._submit(data, vehicle_id, batch_id, max_bytes, max_rows)
            try:
                return future.result(timeout=self.timeout_s)
            except (BrokenProcessPool, CancelledError):  # a worker died (under this batch
                self._discard(pool)  # or another): once more, in a new pool
            except TimeoutError:
                self._discard(pool, kill=True)
                raise ValidatorUnavailable(f"the validation workers did not answer within "
                                           f"{self.timeout_s:g} s", strike=True) from None
        # twice: this batch, or others beside it, killed the workers; not a verdict on it
        raise ValidatorUnavailable("the validation workers died twice under the batch (out "
                                   "of memory, or a crash)", strike=True)

    def close(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def _kill(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's workers now (SIGKILL) and shut it down."""
    for proc in list(getattr(pool, "_processes", {}).values()):
        with contextlib.suppress(Exception):
            proc.kill()
    pool.shutdown(wait=False, cancel_futures=True)


def _orphan_watch(parent: int) -> None:
    """A worker whose server died (SIGKILL, a crash) exits: a pool's worker holds both ends
    of its task pipe and would otherwise wait for ever, with its memory."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


def _init_worker(decode_bytes: int, warm: tuple[str, bytes], nice: int = 0) -> None:
    global _WARM
    threading.Thread(target=_orphan_watch, args=(os.getppid(),), daemon=True,
                     name="orphan-watch").start()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the server's to handle
    if nice:
        os.nice(nice)
    _WARM = warm
    _cap_worker(decode_bytes)


_shared: dict[str, IsolatedValidator] = {}
_shared_lock = threading.Lock()
LANES = {"clean": (2, 0), "suspect": (1, 10)}
"""The validation lanes: their workers, and how much lower their CPU priority is. Batches
of a vehicle whose batches were refused lately are judged apart (``suspect``), so that a
vehicle sending bombs just under the cap, each decompressed in full, spends a worker of
low priority and not the honest vehicles' time."""


def shared_validator(lane: str = "clean") -> IsolatedValidator:
    """The process's :class:`IsolatedValidator` of ``lane`` (started on first use, closed at
    exit)."""
    with _shared_lock:
        if lane not in _shared:
            workers, nice = LANES[lane]
            _shared[lane] = IsolatedValidator(workers=workers, nice=nice)
            atexit.register(_shared[lane].close)
        return _shared[lane]
