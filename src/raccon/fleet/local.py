"""A fleet server in a child process on loopback, for tests, benchmarks and walkthroughs.

:class:`LocalServer` starts ``python -m raccon fleet serve`` on ``127.0.0.1`` with a free
port, waits until ``/healthz`` answers, and stops it (``stop()``: SIGTERM; ``kill()``:
SIGKILL, as a crash). :func:`synthetic_batch` makes a valid Data Collector batch without a
simulation (for load tests).
"""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from raccon.onboard.collector import COLUMNS, DATA_COLLECTOR_SCHEMA, arrow_schema
from raccon.vehicle.http import tls_context


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LocalServer:
    """``raccon fleet serve`` in a child process (loopback only)."""

    def __init__(self, store: Path, db: str | None = None, port: int | None = None,
                 extra_args: tuple[str, ...] = (), log: Path | None = None,
                 tls: tuple[Path, Path] | None = None) -> None:
        self.store = Path(store)
        self.tls = tls  # (certificate, key): serve HTTPS
        self.db = db
        self.port = port or free_port()
        self.extra_args = extra_args
        self.log = log or self.store.parent / f"server-{self.port}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"{'https' if self.tls else 'http'}://127.0.0.1:{self.port}"

    def start(self, timeout_s: float = 30.0) -> LocalServer:
        import httpx

        cmd = [sys.executable, "-m", "raccon", "fleet", "serve", "--store", str(self.store),
               "--host", "127.0.0.1", "--port", str(self.port), *self.extra_args]
        if self.db:
            cmd += ["--db", self.db]
        if self.tls:
            cmd += ["--tls-cert", str(self.tls[0]), "--tls-key", str(self.tls[1])]
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"fleet server exited with {self.proc.returncode}: "
                                   f"{self.log.read_text()[-2000:]}")
            try:
                ctx = tls_context(self.tls[0] if self.tls else None)
                if httpx.get(f"{self.url}/healthz", timeout=1.0,
                             verify=ctx).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.05)
        self.kill()
        raise RuntimeError(f"fleet server did not answer within {timeout_s} s")

    def _signal(self, sig: int) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def stop(self) -> None:
        self._signal(signal.SIGTERM)

    def kill(self) -> None:
        """SIGKILL: the server dies at once, wherever it is (a crash or power loss)."""
        self._signal(signal.SIGKILL)

    def __enter__(self) -> LocalServer:
        return self.start()

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()


def synthetic_batch(vehicle_id: str, env: str = "highway-day-clear", rows: int = 600,
                    seed: int = 0, start_utc: datetime | None = None,
                    batch_id: str | None = None) -> tuple[str, bytes]:
    """A valid Data Collector batch of plausible benign following at 100 Hz."""
    rng = np.random.default_rng(seed)
    batch_id = batch_id or str(uuid.UUID(bytes=rng.bytes(16), version=4))
    t = np.arange(rows) * 0.01
    a_p = 0.3 * np.sin(0.2 * t + rng.uniform(0, 6))
    v = 25.0 + np.cumsum(a_p) * 0.01
    cols: dict[str, np.ndarray] = {
        "time_s": t, "v2v_accel_mps2": a_p, "speed_p_mps": v + rng.normal(0, 0.05, rows),
        "speed_e_mps": v, "gap_m": 15.0 + rng.normal(0, 0.05, rows), "accel_e_mps2": a_p,
        "radar_new": (np.arange(rows) % 4) == 0, "v2v_seq": 1 + np.arange(rows) // 10,
        "comp_accel_mps2": a_p, "pred_accel_mps2": a_p + rng.normal(0, 0.02, rows),
        "anomaly": np.zeros(rows, bool), "no_comm": np.zeros(rows, bool),
        "mode": np.zeros(rows, np.int8), "choice": np.zeros(rows, np.int8),
        "sensor_fault": np.zeros(rows, bool), "applied_accel_mps2": a_p,
        "msg_check": np.zeros(rows, np.int8), "guard_lag_s": np.full(rows, 0.3),
    }
    table = pa.table({k: np.asarray(cols[k]).astype(COLUMNS[k][0]) for k in COLUMNS},
                     schema=arrow_schema())
    start = start_utc or datetime(2026, 12, 1, 8, 0, tzinfo=UTC)
    table = table.replace_schema_metadata({
        "raccon.batch_id": batch_id, "raccon.vehicle_id": vehicle_id, "raccon.env": env,
        "raccon.start_utc": start.isoformat(), "raccon.model_version": "1-synthetic",
        "raccon.schema_version": DATA_COLLECTOR_SCHEMA})
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return batch_id, buf.getvalue()
