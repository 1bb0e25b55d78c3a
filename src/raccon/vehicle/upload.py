"""Sending a vehicle's pending Data Collector batches to the fleet service.

A batch in ``logs_dir`` (``<batch_id>.parquet``) is pending until the service acknowledges it
(``201 stored`` or ``200 duplicate``, which the service sends only once the batch is durable);
then it moves to ``logs_dir/sent/``. A batch the service refuses for good (``422`` invalid,
``409`` conflicting, ``413`` too large, with ``"refused": true`` in the body) moves to
``logs_dir/rejected/`` with the service's reason beside it, so nothing is deleted and it is
not retried forever; so does a file that is no readable batch (a power loss can truncate the
newest one). A network error or a ``5xx`` is retried a few times with back-off, then
the upload stops and the batch stays pending: running the command again resumes where it
stopped. Any other answer (``401``/``403``: a wrong or revoked token, another vehicle's logs)
stops at once, the batch still pending.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pyarrow as pa
import pyarrow.parquet as pq

from raccon.vehicle.http import client as http_client


class UploadError(RuntimeError):
    """The upload stopped; what was acknowledged before stays marked as sent."""


@dataclass
class UploadReport:
    sent: list[str] = field(default_factory=list)
    duplicate: list[str] = field(default_factory=list)
    rejected: dict[str, str] = field(default_factory=dict)
    pending: list[str] = field(default_factory=list)
    error: str | None = None


def pending_batches(logs_dir: Path) -> list[Path]:
    """Batch files not yet acknowledged, oldest first (by name within equal times)."""
    files = [p for p in Path(logs_dir).glob("*.parquet") if not p.name.startswith(".")]
    return sorted(files, key=lambda p: (p.stat().st_mtime_ns, p.name))


def _vehicle_of(path: Path) -> str | None:
    """The vehicle a batch file names, or ``None`` if it is no readable batch."""
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError, pa.ArrowException):
        return None
    vid = meta.get(b"raccon.vehicle_id")
    return None if vid is None else vid.decode("utf-8", "replace")


def _move(path: Path, sub: str) -> Path:
    dest_dir = path.parent / sub
    dest_dir.mkdir(exist_ok=True)
    dest = dest_dir / path.name
    os.replace(path, dest)
    return dest


def upload(server: str, token: str, logs_dir: Path, *, client: httpx.Client | None = None,
           retries: int = 3, backoff_s: float = 0.5, timeout_s: float = 60.0,
           sleep: Callable[[float], None] = time.sleep,
           ca_cert: Path | None = None) -> UploadReport:
    """Upload every pending batch; returns what happened to each (see the module docstring)."""
    logs_dir = Path(logs_dir)
    if not logs_dir.is_dir():
        raise UploadError(f"no logs directory {logs_dir}")
    report = UploadReport()
    own = client is None
    http = client or http_client(timeout_s, ca_cert)
    base = server.rstrip("/")
    queue = pending_batches(logs_dir)
    try:
        for i, path in enumerate(queue):
            batch_id = path.stem
            vehicle = _vehicle_of(path)
            if vehicle is None:  # truncated by a power loss, or not a batch: set aside
                why = "unreadable: not a complete Data Collector batch"
                report.rejected[batch_id] = why
                _move(path, "rejected").with_suffix(".reason.txt").write_text(why + "\n")
                continue
            url = f"{base}/v1/vehicles/{vehicle}/batches/{batch_id}"
            data = path.read_bytes()
            attempt = 0
            while True:
                try:
                    r = http.put(url, content=data,
                                 headers={"Authorization": f"Bearer {token}",
                                          "Content-Type": "application/vnd.apache.parquet"})
                except httpx.HTTPError as err:
                    status, detail, final = None, f"{type(err).__name__}: {err}", False
                else:
                    status, detail, final = r.status_code, *_detail(r)
                if status in (200, 201):
                    (report.duplicate if status == 200 else report.sent).append(batch_id)
                    _move(path, "sent")
                    break
                if final:
                    report.rejected[batch_id] = detail
                    dest = _move(path, "rejected")
                    dest.with_suffix(".reason.txt").write_text(f"HTTP {status}: {detail}\n")
                    break
                if status is not None and status < 500:
                    report.pending = [p.stem for p in queue[i:]]
                    report.error = f"HTTP {status}: {detail}"
                    return report
                attempt += 1
                if attempt > retries:
                    report.pending = [p.stem for p in queue[i:]]
                    report.error = (f"{url}: " + (f"HTTP {status}: {detail}" if status
                                                  else detail) + f" (after {retries} retries)")
                    return report
                sleep(backoff_s * 2 ** (attempt - 1))
    finally:
        if own:
            http.close()
    return report


def _detail(r: httpx.Response) -> tuple[str, bool]:
    """The service's explanation, and whether it refused the batch for good."""
    try:
        body = r.json()
    except ValueError:
        return r.text[:300], False
    if isinstance(body, dict) and "detail" in body:
        return str(body["detail"])[:1000], body.get("refused") is True and r.status_code in (
            409, 413, 422)
    return str(body)[:300], False
