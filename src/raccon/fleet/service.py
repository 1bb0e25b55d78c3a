"""The fleet service's operations, shared by the HTTP app and the ``raccon fleet`` commands.

:class:`Fleet` joins the metadata database (:mod:`raccon.fleet.db`) and the file store
(:mod:`raccon.fleet.store`). Storing a batch is idempotent on its client-chosen batch id: the
same id with the same bytes is stored once (``"duplicate"`` the second time), the same id with
other bytes is refused (``BatchConflict``), and a batch is recorded only once its file is
durable. Publishing copies a bundle into ``models/<N>`` with metadata signed by the fleet's
Ed25519 key (:mod:`raccon.fleet.signing`), then records version ``N``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from raccon.fleet import signing
from raccon.fleet.db import BatchRecord, FleetDB, FleetDBError, _iso, check_id, utc_now
from raccon.fleet.store import FileStore, StoreBusy, StoreMismatch, fsync_dir, write_durably
from raccon.fleet.validate import MAX_BATCH_BYTES, BatchInfo, shared_validator
from raccon.onboard.bundle import BundleError, load_bundle

DEFAULT_DB = "sqlite:///fleet-store/fleet.db"
DEFAULT_STORE = Path("fleet-store")


METADATA_FILE = "metadata.json"
STORE_ID_FILE = ".store-id"


class BatchConflict(ValueError):
    """A batch id already stored with other content."""


class StoreDamaged(RuntimeError):
    """A recorded file of the store is missing or unreadable (the operator must look)."""


@dataclass(frozen=True)
class StoreResult:
    status: str  # "stored" or "duplicate"
    record: BatchRecord


def default_db_url(store: Path) -> str:
    return f"sqlite:///{Path(store) / 'fleet.db'}"


class Fleet:
    """One fleet: its database and its store."""

    def __init__(self, db_url: str | None, store: Path, recover: bool = False,
                 max_batch_bytes: int = MAX_BATCH_BYTES) -> None:
        self.store = FileStore(Path(store))
        self.db = FleetDB(db_url or default_db_url(Path(store)))
        try:
            self.store_id = self._bind()
        except BaseException:
            self.db.close()
            raise
        self.max_batch_bytes = max_batch_bytes
        self.recovered: dict[str, int] = {}
        self._lock = None
        if recover:  # the serving process: own the store, then clean what a crash left
            self._lock = self.store.lock()
            try:
                self.recovered = self.store.recover(self.db.batch_paths())
            except BaseException:
                self.close()
                raise

    def _bind(self) -> str:
        """The store and the database name each other (one random id in ``STORE/.store-id``
        and in the database): opening a store with another fleet's database, a forgotten or
        mistyped ``--db``, is refused before anything is changed."""
        path = self.store.root / STORE_ID_FILE
        mine = path.read_text().strip() if path.is_file() else None
        theirs = self.db.get_meta("store_id")
        if mine is None and theirs is None:  # a new fleet
            claimed = self.db.claim_meta("store_id", str(uuid.uuid4()))
            write_durably(path, claimed.encode(), self.store.tmp)
            return claimed
        if mine == theirs:
            assert mine is not None
            return mine
        if mine is None:
            raise StoreMismatch(f"database {self.db.url} belongs to the store with id "
                                f"{theirs}, and {self.store.root} is not it (no {STORE_ID_FILE})")
        if theirs is None:
            raise StoreMismatch(f"store {self.store.root} (id {mine}) belongs to another "
                                f"database than {self.db.url}, which is new: pass the --db it "
                                "was created with")
        raise StoreMismatch(f"store {self.store.root} has id {mine} but database {self.db.url} "
                            f"belongs to store {theirs}")

    def close(self) -> None:
        self.db.close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    # ---------------------------------------------------------------- uploads
    def store_batch(self, vehicle_id: str, batch_id: str, data: bytes,
                    now: datetime | None = None, suspect: bool = False) -> StoreResult:
        """Validate and durably store one upload of ``vehicle_id`` (raises ``BatchInvalid``);
        ``suspect`` (its batches were refused lately) validates it in a lane of its own."""
        digest = hashlib.sha256(data).hexdigest()
        prior = self.db.get_batch(vehicle_id, batch_id)
        if prior is not None:
            return self._same(prior, digest)
        # decoded in a memory-capped worker process (a decompression bomb fails there)
        validator = shared_validator("suspect" if suspect else "clean")
        info: BatchInfo = validator(data, vehicle_id, batch_id, self.max_batch_bytes)
        rel = self.store.log_relpath(vehicle_id, info.day, batch_id, digest)
        self.store.write_log(rel, data)
        rec = BatchRecord(batch_id=batch_id, vehicle_id=vehicle_id, env=info.env, day=info.day,
                          start_utc=info.start_utc, model_version=info.model_version,
                          rows=info.rows, flagged_rows=info.flagged_rows, bytes=len(data),
                          sha256=digest, path=rel, received_utc=_iso(now or utc_now()))
        if not self.db.insert_batch(rec):  # another request stored the same id meanwhile
            prior = self.db.get_batch(vehicle_id, batch_id)
            assert prior is not None
            if prior.path != rel:  # other bytes: ours was never acknowledged, remove it
                self.store.remove(rel)
            return self._same(prior, digest)
        return StoreResult("stored", rec)

    @staticmethod
    def _same(prior: BatchRecord, digest: str) -> StoreResult:
        if prior.sha256 != digest:
            raise BatchConflict(f"batch {prior.batch_id} is already stored with other content")
        return StoreResult("duplicate", prior)

    # ---------------------------------------------------------------- versions
    def latest_metadata(self) -> dict[str, Any] | None:
        latest = self.db.latest_version()
        if latest is None:
            return None
        path = self.store.model_dir(latest["version"]) / METADATA_FILE
        try:
            doc: dict[str, Any] = json.loads(path.read_text())
        except (OSError, ValueError) as err:
            raise StoreDamaged(f"version {latest['version']}'s metadata is unreadable: "
                               f"{err}") from None
        return doc

    def model_file(self, version: int, name: str) -> Path | None:
        """A published file, or ``None`` (unknown version, or a name not in its metadata)."""
        d = self.store.model_dir(version)
        meta = d / METADATA_FILE
        if not meta.is_file():
            return None
        files = json.loads(meta.read_text())["signed"]["files"]
        if name == METADATA_FILE:
            return meta
        if name not in files:
            return None
        return d / name

    def publish(self, bundle_dir: Path, key_path: Path, *, expiry_days: float | None = None,
                now: datetime | None = None, source: str | None = None,
                report: dict[str, Any] | None = None, public_source: str | None = None
                ) -> int:
        """Publish a bundle as the next version; returns its number. ``source`` (default
        the bundle's path) is recorded for the administrators; the signed metadata, which
        anyone may fetch, says ``public_source`` (default the bundle directory's name)."""
        key = signing.load_private_key(Path(key_path))
        try:
            bundle = load_bundle(bundle_dir)
        except BundleError as err:
            raise BundleError(f"cannot publish {bundle_dir}: {err}") from None
        days = signing.DEFAULT_EXPIRY_DAYS if expiry_days is None else expiry_days
        if not days > 0:
            raise ValueError("expiry must be a positive number of days")
        with self.store.publish_lock():  # one publisher at a time: version numbers in order
            latest = self.db.latest_version()
            version = 1 if latest is None else int(latest["version"]) + 1
            created = now or utc_now()
            expires = created + timedelta(days=days)
            staging = self.store.staging_dir()
            try:
                public = public_source or Path(bundle_dir).name
                return self._publish_staged(staging, Path(bundle_dir), bundle.version, key,
                                            version, created, expires, source, report,
                                            public)
            finally:
                shutil.rmtree(staging, ignore_errors=True)  # gone already once published

    def _publish_staged(self, staging: Path, bundle_dir: Path, model_version: str,
                        key: Any, version: int, created: datetime, expires: datetime,
                        source: str | None, report: dict[str, Any] | None,
                        public_source: str) -> int:
        files: dict[str, Path] = {}
        for p in sorted(Path(bundle_dir).iterdir()):
            # a version directory republished (a known-good rollback) holds the old signed
            # metadata: never a bundle file, and a name vehicles refuse
            if p.is_file() and not p.name.startswith(".") and p.name != METADATA_FILE:
                if p.name == "bundle.json":  # served to anyone: no path of this server
                    _write_public_bundle_json(p, staging / p.name)
                else:
                    shutil.copyfile(p, staging / p.name)
                files[p.name] = staging / p.name
        # the signed metadata is public too: the source's name, not its path (the database
        # keeps the path, for the administrators)
        signed = signing.build_targets(version, files, model_version=model_version,
                                       created=created, expires=expires,
                                       extra={"source": public_source})
        doc = signing.sign_metadata(signed, key)
        # what vehicles will check, checked before anything is recorded
        signing.verify_metadata(doc, key.public_key(), created)
        (staging / METADATA_FILE).write_text(json.dumps(doc, indent=1, sort_keys=True))
        for p in staging.iterdir():
            fd = os.open(p, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(staging)
        final = self.store.model_dir(version)
        if final.exists():  # left by a publish that crashed before recording it
            shutil.rmtree(final)
        os.replace(staging, final)
        fsync_dir(final.parent)
        try:
            self.db.add_version(version, model_version, created, expires,
                                source or str(Path(bundle_dir)), json.dumps(report or {}))
        except FleetDBError:
            shutil.rmtree(final, ignore_errors=True)
            raise
        return version

    def current_bundle_dir(self) -> Path | None:
        latest = self.db.latest_version()
        return None if latest is None else self.store.model_dir(latest["version"])

    def stats(self) -> dict[str, Any]:
        per_vehicle = self.db.batch_totals()  # one aggregate query, not every row
        latest = self.db.latest_version()
        return {"batches": sum(t["batches"] for t in per_vehicle.values()),
                "rows": sum(t["rows"] for t in per_vehicle.values()),
                "flagged_rows": sum(t["flagged_rows"] for t in per_vehicle.values()),
                "batches_per_vehicle": {v: t["batches"] for v, t in per_vehicle.items()},
                "latest_version": None if latest is None else latest["version"]}


def _write_public_bundle_json(src: Path, dest: Path) -> None:
    """``bundle.json`` as published: the training data's path (``data.path``, a path on the
    machine that trained it) cut to its last component."""
    meta = json.loads(src.read_text())
    data = meta.get("data")
    if isinstance(data, dict) and isinstance(data.get("path"), str):
        data["path"] = Path(data["path"]).name
    dest.write_text(json.dumps(meta, indent=1))


__all__ = ["BatchConflict", "DEFAULT_DB", "DEFAULT_STORE", "Fleet", "StoreBusy", "StoreMismatch",
           "StoreResult", "check_id", "default_db_url"]
