"""The fleet's file store: uploaded logs as Parquet, published model versions.

Layout of ``STORE``::

    logs/vehicle=<id>/day=<YYYY-MM-DD>/<batch_id>_<sha16>.parquet   Hive partitioning: DuckDB
                                                            (read_parquet('logs/**/*.parquet',
                                                            hive_partitioning=true)), Spark or
                                                            Ray read the store as one table
    models/<N>/bundle.json, weights.npz, metadata.json      published version N (immutable)
    tmp/                                                    writes in progress

Durability: a file is written under ``tmp/``, flushed and fsynced, renamed into place (atomic
on POSIX), and the directory fsynced, before the database row that makes it visible is
committed; the upload is acknowledged only after that commit. A crash can therefore leave a
temporary file (removed by :meth:`FileStore.recover` at start-up) or a complete log file with
no row (an unacknowledged upload the vehicle will send again; recovery moves it to
``orphans/``), but never
an acknowledged batch without its file, nor a half-written file under ``logs/``. Directories
created for a write are fsynced into their parents too (the first batch of a vehicle or a day
survives a power loss). A log file's name carries the first 16 hex digits of its SHA-256, so
two racing uploads of one batch id with different bytes never write the same path: the one
whose row commits keeps its file, the other removes its own.

One server process owns a store: :meth:`FileStore.lock` takes an exclusive lock on
``STORE/.lock`` for its lifetime, so a second ``raccon fleet serve`` on the same store refuses
to start (its start-up recovery would remove the first one's files in progress).
"""

from __future__ import annotations

import fcntl
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO

#: age (s) after which a staging directory in ``tmp/`` counts as abandoned
STALE_S = 24 * 3600.0


class StoreBusy(RuntimeError):
    """Another server process holds the store."""


class StoreMismatch(RuntimeError):
    """The database does not describe this store (a wrong ``--db`` or ``--store``)."""


def fsync_path(path: Path) -> None:
    """Flush a file's data, or a directory's entries, to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def make_dirs_durably(path: Path) -> None:
    """``mkdir -p`` that fsyncs each new directory's parent, so the new entries are durable."""
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir()
        except FileExistsError:
            continue
        fsync_path(d.parent)


def write_durably(final: Path, data: bytes, tmp_dir: Path) -> None:
    """Write ``data`` to ``final`` atomically and durably (temp file, fsync, rename, fsync)."""
    make_dirs_durably(final.parent)
    tmp = tmp_dir / f"{uuid.uuid4().hex}.part"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o640)
    try:
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or a bad name leaves nothing behind
        raise
    fsync_path(final.parent)


class FileStore:
    """Paths and durable writes under one root directory."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.logs = self.root / "logs"
        self.models = self.root / "models"
        self.tmp = self.root / "tmp"
        self.orphans = self.root / "orphans"
        for d in (self.logs, self.models, self.tmp):
            d.mkdir(parents=True, exist_ok=True)

    def log_relpath(self, vehicle_id: str, day: str, batch_id: str, sha256: str) -> str:
        return f"logs/vehicle={vehicle_id}/day={day}/{batch_id}_{sha256[:16]}.parquet"

    def write_log(self, relpath: str, data: bytes) -> None:
        write_durably(self.root / relpath, data, self.tmp)

    def remove(self, relpath: str) -> None:
        (self.root / relpath).unlink(missing_ok=True)

    @contextmanager
    def publish_lock(self, blocking: bool = True) -> Iterator[None]:
        """Wait for, then hold, ``STORE/.publish.lock`` (publishers run one at a time);
        with ``blocking=False``, :class:`StoreBusy` if another holds it."""
        with open(self.root / ".publish.lock", "ab") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            except BlockingIOError:
                raise StoreBusy(f"{self.root} is being published to") from None
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def lock(self) -> IO[bytes]:
        """Hold ``STORE/.lock`` exclusively (until the returned file is closed)."""
        f = open(self.root / ".lock", "ab")
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.close()
            raise StoreBusy(f"store {self.root} is in use by another fleet server") from None
        return f

    def read(self, relpath: str) -> bytes:
        return (self.root / relpath).read_bytes()

    def model_dir(self, version: int) -> Path:
        return self.models / str(int(version))

    def staging_dir(self) -> Path:
        d = self.tmp / f"model-{uuid.uuid4().hex}"
        d.mkdir()
        return d

    def recover(self, known_logs: set[str], now: float | None = None) -> dict[str, int]:
        """Clean what a crash can leave: temporary files, and log files no row refers to
        (moved to ``STORE/orphans/``, never deleted). The caller has checked that the database
        is this store's (:class:`raccon.fleet.service.Fleet` binds them by id).

        Upload temporaries (``*.part``) are the dead server's own and always go; model
        staging and retraining directories may belong to a ``raccon fleet publish`` or
        ``retrain`` running beside the new server, so only those older than
        :data:`STALE_S` go. Returns counts of what was removed (``tmp``, ``orphan_logs``).
        """
        removed_tmp = 0
        now = time.time() if now is None else now
        for p in list(self.tmp.iterdir()):
            if p.suffix != ".part" and now - p.stat().st_mtime < STALE_S:
                continue
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed_tmp += 1
        files = [p for p in self.logs.rglob("*") if p.is_file()]
        unknown = [p for p in files if p.relative_to(self.root).as_posix() not in known_logs]
        for p in unknown:  # set aside, never deleted: the vehicle will send the batch again
            dest = self.orphans / p.relative_to(self.logs)
            make_dirs_durably(dest.parent)
            os.replace(p, dest)
        return {"tmp": removed_tmp, "orphan_logs": len(unknown)}

    def partial_files(self) -> list[Path]:
        """Files under ``logs/`` that are not complete Parquet files (should always be none)."""
        bad = []
        for p in self.logs.rglob("*"):
            if not p.is_file():
                continue
            if p.suffix != ".parquet" or p.stat().st_size < 12:
                bad.append(p)
                continue
            with open(p, "rb") as f:
                head = f.read(4)
                f.seek(-4, os.SEEK_END)
                tail = f.read(4)
            if head != b"PAR1" or tail != b"PAR1":
                bad.append(p)
        return bad
