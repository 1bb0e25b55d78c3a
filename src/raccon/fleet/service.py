"""The fleet service's operations, shared by the HTTP app and the ``raccon fleet`` commands.

:class:`Fleet` joins the metadata database (:mod:`raccon.fleet.db`) and the file store
(:mod:`raccon.fleet.store`). Storing a batch is idempotent on its client-chosen batch id: the
same id with the same bytes is stored once (``"duplicate"`` the second time), the same id with
other bytes is refused (``BatchConflict``), and a batch is recorded only once its file is
durable. Publishing copies a bundle into ``models/<N>`` and proposes it in the store's TUF
repository (:mod:`raccon.fleet.tuf_repo`); version ``N`` is recorded once the proposal has its
threshold of targets signatures.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from raccon.fleet import signing
from raccon.fleet.db import BatchRecord, FleetDB, _iso, check_id, utc_now
from raccon.fleet.store import FileStore, StoreBusy, StoreMismatch, fsync_path, write_durably
from raccon.fleet.tuf_repo import FleetRepository, Lifetimes, Proposal, TrustError
from raccon.fleet.validate import MAX_BATCH_BYTES, BatchInfo, shared_validator
from raccon.onboard.bundle import BundleError, load_bundle

DEFAULT_DB = "sqlite:///fleet-store/fleet.db"
DEFAULT_STORE = Path("fleet-store")


#: the earlier format's signed metadata in a version's directory (read only to migrate)
LEGACY_METADATA = "metadata.json"
STORE_ID_FILE = ".store-id"


class BatchConflict(ValueError):
    """A batch id already stored with other content."""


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
        self._repo: FleetRepository | None = None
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
    def repo(self, now: datetime | None = None, expiry_days: float | None = None,
             lifetimes: Lifetimes | None = None) -> FleetRepository:
        """The store's TUF repository (:mod:`raccon.fleet.tuf_repo`); ``now`` fixes its clock,
        ``expiry_days`` the lifetime of targets it signs, ``lifetimes`` all (for init)."""
        if now is None and expiry_days is None and lifetimes is None:
            if self._repo is None:
                self._repo = FleetRepository(self.store.root, lock=self.store.publish_lock)
            return self._repo
        return FleetRepository(self.store.root, lock=self.store.publish_lock,
                               now=None if now is None else (lambda: now),
                               lifetimes=lifetimes, targets_days=expiry_days)

    def init_trust(self, root_keys: list[Path], root_threshold: int, targets_keys: list[Path],
                   targets_threshold: int, *, legacy_key: Path | None = None,
                   now: datetime | None = None, lifetimes: Lifetimes | None = None,
                   carry_over: bool = True) -> Proposal:
        """Make the store's TUF repository. A store that published versions in the earlier
        format carries its latest one over as targets version 1 (its files checked against
        their old signed metadata first); ``legacy_key`` (that format's ``signing.key``) signs a
        handover for vehicles that trust only it. ``carry_over=False`` starts with no
        release (the next publish takes the next number)."""
        repo = self.repo(now, lifetimes=lifetimes or Lifetimes())
        if repo.initialized:
            raise TrustError(f"{repo.meta_dir} already holds a root; change it with raccon "
                             "fleet rotate-root")
        latest = self.db.latest_version() if carry_over else None
        release = None if latest is None else self._legacy_release(int(latest["version"]),
                                                                   latest["model_version"])
        if legacy_key is not None:
            signing.load_private_key(Path(legacy_key))  # refuse a bad key before anything
        prop = repo.init(root_keys, root_threshold, targets_keys, targets_threshold,
                         release=release)
        if legacy_key is not None:
            repo.write_handover(Path(legacy_key))
        return prop

    def handover(self, legacy_key: Path, now: datetime | None = None) -> Path:
        """Sign the handover again (it expires with the root's lifetime)."""
        return self.repo(now).write_handover(Path(legacy_key))

    def _legacy_release(self, version: int, model_version: str
                        ) -> tuple[int, str, dict[str, Path], str]:
        d = self.store.model_dir(version)
        try:
            signed = json.loads((d / LEGACY_METADATA).read_text())["signed"]
            listed = signed["files"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise TrustError(f"version {version}'s metadata ({d / LEGACY_METADATA}) is "
                             f"unreadable: {err}; give --no-carry-over to start without it "
                             "and publish a bundle after") from None
        files = {}
        for name, info in sorted(listed.items()):
            try:
                same = signing.file_info(d / name) == info
            except OSError:
                same = False
            if not same:
                raise TrustError(f"version {version}'s {name} differs from its signed "
                                 "metadata (the store was changed): give --no-carry-over to "
                                 "start without it and publish a bundle after")
            files[name] = d / name
        return version, model_version, files, str(signed.get("source", d.name))

    def publish(self, bundle_dir: Path, keys: list[Path], *, expiry_days: float | None = None,
                now: datetime | None = None, source: str | None = None,
                report: dict[str, Any] | None = None, public_source: str | None = None
                ) -> Proposal:
        """Propose a bundle as the next version, signed with the targets ``keys`` (private key
        files); it is published once the proposal has the targets threshold of signatures
        (at once if ``keys`` suffice, else after :meth:`approve`). ``source`` (default the
        bundle's path) is recorded for the administrators; the release, which anyone may
        fetch, says ``public_source`` (default the bundle directory's name)."""
        repo = self.repo(now, expiry_days)
        signers = repo.signers(keys)
        try:
            bundle = load_bundle(bundle_dir)
        except BundleError as err:
            raise BundleError(f"cannot publish {bundle_dir}: {err}") from None
        with repo.locked():  # one publisher at a time: version numbers in order
            repo.refuse_pending()
            latest = self.db.latest_version()
            in_force = repo.release_in_force()  # ahead of the table after a crash
            version = 1 + max(0 if latest is None else int(latest["version"]),
                              0 if in_force is None else int(in_force["version"]))
            created = now or utc_now()
            files = self._stage(Path(bundle_dir), version)
            record = {"version": version, "model_version": bundle.version,
                      "created": _iso(created), "source": source or str(Path(bundle_dir)),
                      "report": report or {}}
            try:
                prop = repo.propose_release(version, bundle.version, files,
                                            public_source or Path(bundle_dir).name, signers,
                                            record)
            except BaseException:
                # kept if vehicles may be fetching them, or a proposal names them
                if not repo.names_release(version) and not repo.has_proposal():
                    shutil.rmtree(self.store.model_dir(version), ignore_errors=True)
                raise
            if prop.complete:
                self._record(prop)
            return prop

    def approve(self, keys: list[Path], now: datetime | None = None,
                signed_file: Path | None = None, expect: str | None = None) -> Proposal:
        """Sign the pending proposal with more targets keys (and the signatures added
        offline to ``signed_file``), if it is still the one whose signed bytes hash to
        ``expect``; record its version once published."""
        repo = self.repo(now)
        signers = repo.signers(keys, allow_none=True)  # a complete one needs none
        with repo.locked():
            prop = repo.approve(signers, signed_file, expect)
            if prop.complete:
                self._record(prop)
        return prop

    def renew(self, keys: list[Path], *, expiry_days: float | None = None,
              now: datetime | None = None) -> Proposal:
        """Propose the targets in force again with a new expiry (offline keys sign it)."""
        repo = self.repo(now, expiry_days)
        return repo.propose_renewal(repo.signers(keys))

    def withdraw(self) -> Proposal | None:
        """Drop the pending proposal (and the files of the version it would have added)."""
        repo = self.repo()
        with repo.locked():
            prop = repo.withdraw()
            if prop is not None and prop.release is not None:
                version = int(prop.release["version"])
                recorded = {int(v["version"]) for v in self.db.list_versions()}
                if version not in recorded and not repo.names_release(version):
                    shutil.rmtree(self.store.model_dir(version), ignore_errors=True)
            return prop

    def _record(self, prop: Proposal) -> None:
        rec = prop.record
        if not rec:  # a renewal, or a version carried over from the earlier format
            return
        self.db.add_version(int(rec["version"]), rec["model_version"],
                            signing.parse_utc(rec["created"]), prop.metadata.signed.expires,
                            rec["source"], json.dumps(rec["report"]))

    def _stage(self, bundle_dir: Path, version: int) -> dict[str, Path]:
        """Copy a bundle's files into ``models/N`` durably; returns name -> final path."""
        staging = self.store.staging_dir()
        try:
            names = []
            for p in sorted(bundle_dir.iterdir()):
                # a version directory republished (a known-good rollback) may hold the
                # earlier format's signed metadata: never a bundle file
                if p.is_file() and not p.name.startswith(".") and p.name != LEGACY_METADATA:
                    if p.name == "bundle.json":  # served to anyone: no path of this server
                        _write_public_bundle_json(p, staging / p.name)
                    else:
                        shutil.copyfile(p, staging / p.name)
                    names.append(p.name)
            for name in names:
                fsync_path(staging / name)
            fsync_path(staging)
            final = self.store.model_dir(version)
            if final.exists():  # left by a publish that crashed or was withdrawn
                shutil.rmtree(final)
            os.replace(staging, final)
            fsync_path(final.parent)
        finally:
            shutil.rmtree(staging, ignore_errors=True)  # gone already once moved
        return {name: final / name for name in names}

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
