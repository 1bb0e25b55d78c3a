"""The fleet's update repository: The Update Framework (TUF) metadata, written with python-tuf.

The four top-level TUF roles, each with Ed25519 keys made by ``raccon fleet keygen``:

* **root** names the keys of every role and how many of them must sign (offline keys; by
  default any 2 of 3). A new root is valid only when signed by a threshold of the old root's
  keys *and* of its own (:func:`FleetRepository.rotate_root`); vehicles follow the chain.
* **targets** lists the published model version's files with their lengths and hashes
  (offline keys with a threshold, by default 2 of 3: the retraining service *proposes*, a
  release key *approves*), so one compromised machine cannot ship a model on its own. A
  targets version expires after 90 days unless it is renewed (signed again offline).
* **snapshot** names the targets version in force (against mix-and-match); an online key
  kept in the store; 1 day.
* **timestamp** names the snapshot in force, with its length and hash (against freeze and
  endless data); an online key kept in the store; 6 hours by default, renewed by the server
  once half of it has passed. A man in the middle can therefore hold a vehicle on an old
  version for hours, not weeks.

Layout under ``STORE/tuf``::

    metadata/N.root.json, N.targets.json, N.snapshot.json, timestamp.json   (consistent
                                                   snapshots: what the server serves)
    targets/<sha256>.release.json                  release pointers, by content
    keys/snapshot.key, keys/timestamp.key          the online keys (0600), and their .pub
    proposal.json                                  a targets version waiting for signatures
    handover.json                                  (migration) the first root, vouched for by
                                                   the fleet's earlier single signing key

A published version ``N`` is three targets: ``release.json`` (``{"version": N,
"model_version": ..., "files": [...], "source": ...}``) and ``models/N/<file>`` for each bundle
file (kept in ``STORE/models/N``). Targets URLs carry the file's SHA-256 before its name
(TUF's consistent snapshots), so a vehicle never mixes two releases. Delegated targets roles
are not used: the fleet has one model family; a delegation per vehicle type is the way to
give each family its own keys when bundles are made per type.

Root and targets need several signatures, which python-tuf's ``Repository.edit`` (one
open-and-close) does not model, so they are built here and checked with python-tuf's
``verify_delegate`` before anything is written; snapshot and timestamp go through
``Repository.do_snapshot`` and ``do_timestamp``.
"""

from __future__ import annotations

import hashlib
import json
import re
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from copy import deepcopy
from dataclasses import dataclass, field, replace
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from securesystemslib.signer import CryptoSigner, Key, Signer, SSlibKey
from tuf.api.exceptions import UnsignedMetadataError
from tuf.api.metadata import (
    Metadata,
    MetaFile,
    Root,
    Signed,
    Snapshot,
    TargetFile,
    Targets,
    Timestamp,
)
from tuf.api.serialization import DeserializationError
from tuf.api.serialization.json import JSONSerializer
from tuf.repository import Repository

from raccon.fleet import signing
from raccon.fleet.store import write_durably

RELEASE = "release.json"
ONLINE_ROLES = ("snapshot", "timestamp")
_ROLES = ("root", "targets", "snapshot", "timestamp")
OFFLINE_ROLES = ("root", "targets")
#: snapshot versions kept on the server (a vehicle asks for the one the timestamp names)
KEEP_SNAPSHOTS = 8
_META_NAME = re.compile(r"(?:(\d{1,9})\.(root|snapshot|targets)|timestamp)\.json")
_RELEASE_TARGET = re.compile(r"([0-9a-f]{64})\.release\.json")
_MODEL_TARGET = re.compile(r"models/(\d{1,9})/([0-9a-f]{64})\.([A-Za-z0-9_][A-Za-z0-9_.-]*)")


class TrustError(ValueError):
    """A trust operation was refused; the message says why and what to do."""


@dataclass(frozen=True)
class Lifetimes:
    """How long each role's metadata is valid once signed."""

    root: timedelta = timedelta(days=365)
    targets: timedelta = timedelta(days=90)
    snapshot: timedelta = timedelta(days=1)
    timestamp: timedelta = timedelta(hours=6)

    def of(self, role: str) -> timedelta:
        life: timedelta = getattr(self, role)
        return life

    def to_json(self) -> dict[str, float]:
        return {role: self.of(role).total_seconds() / 3600 for role in _ROLES}

    @classmethod
    def from_json(cls, doc: Any, where: Path) -> Lifetimes:
        if not isinstance(doc, dict) or set(doc) != set(_ROLES) or not all(
                isinstance(v, int | float) and not isinstance(v, bool) and 0 < v <= 87_600
                for v in doc.values()):
            raise TrustError(f"{where} must give hours (0 to 87600) for exactly "
                             f"{', '.join(_ROLES)}; got {str(doc)[:200]}")
        return cls(**{role: timedelta(hours=doc[role]) for role in _ROLES})


@dataclass
class Proposal:
    """A targets version waiting for its threshold of signatures."""

    metadata: Metadata[Targets]
    release: dict[str, Any] | None  # the release it publishes; None for a renewal
    record: dict[str, Any] = field(default_factory=dict)  # for the versions table
    signed_by: list[str] = field(default_factory=list)  # key ids, valid ones
    threshold: int = 1

    @property
    def complete(self) -> bool:
        return len(self.signed_by) >= self.threshold

    def describe(self) -> str:
        what = ("the first targets, empty" if self.release is None
                and self.metadata.signed.version == 1 else
                "renewal of the targets in force" if self.release is None else
                f"version {self.release['version']} (model {self.release['model_version']})")
        return (f"targets v{self.metadata.signed.version}: {what}, signed by "
                f"{len(self.signed_by)} of the {self.threshold} keys needed")


def key_from_file(path: Path) -> tuple[Key, Signer | None]:
    """The public key in ``path``, and a signer when it is a private key (``NAME.key``)."""
    path = Path(path)
    try:
        head = path.read_bytes()[:64]
    except OSError as err:
        raise TrustError(f"cannot read key {path}: {err.strerror or err}") from None
    if b"PRIVATE KEY" in head:
        private = signing.load_private_key(path)
        public = SSlibKey.from_crypto(private.public_key())
        return public, CryptoSigner(private, public)
    return SSlibKey.from_crypto(signing.load_public_key(path)), None


def keys_from_files(paths: Iterable[Path], what: str) -> tuple[list[Key], list[Signer]]:
    """Public keys (distinct) and the signers among ``paths``."""
    keys: dict[str, Key] = {}
    signers: list[Signer] = []
    for p in paths:
        key, signer = key_from_file(p)
        if key.keyid in keys:
            raise TrustError(f"{what}: {p} is the same key as another one given")
        keys[key.keyid] = key
        if signer is not None:
            signers.append(signer)
    return list(keys.values()), signers


class FleetRepository(Repository):
    """The TUF repository of one fleet store (see the module docstring).

    ``now`` fixes the clock (tests); ``lock`` is held around every change (the store's
    publish lock: one writer at a time across processes). The lifetimes are those given to
    :meth:`init` (kept in ``tuf/lifetimes.json``); ``targets_days`` sets the targets' for
    what this instance signs.
    """

    def __init__(self, store_root: Path, *, now: Callable[[], datetime] | None = None,
                 lifetimes: Lifetimes | None = None, targets_days: float | None = None,
                 lock: Callable[[], AbstractContextManager[Any]] | None = None) -> None:
        from raccon.fleet.db import utc_now

        self.dir = Path(store_root) / "tuf"
        self.meta_dir = self.dir / "metadata"
        self.targets_dir = self.dir / "targets"
        self.keys_dir = self.dir / "keys"
        self.tmp = Path(store_root) / "tmp"
        self.clock = now or utc_now
        self.lifetimes = lifetimes or self._stored_lifetimes()
        if targets_days is not None:
            if not targets_days > 0:
                raise TrustError(f"targets expiry: got {targets_days} days; must be positive")
            self.lifetimes = replace(self.lifetimes, targets=timedelta(days=targets_days))
        self._outer_lock = lock or nullcontext
        self._rlock = threading.RLock()
        self._depth = 0
        self._fresh: set[str] = set()
        self._online: dict[str, tuple[tuple[int, int, int], Signer]] = {}
        self._hashes: dict[tuple[str, int, int], str] = {}

    @contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the repository (reentrant within this process; across processes through
        the lock given at construction)."""
        with self._rlock:
            outer = self._outer_lock() if self._depth == 0 else nullcontext()
            with outer:
                self._depth += 1
                try:
                    yield
                finally:
                    self._depth -= 1

    def signers(self, paths: Iterable[Path]) -> list[Signer]:
        """Signers from private targets key files, refusing public or foreign keys."""
        out: list[Signer] = []
        allowed = set(self.role_keyids("targets"))
        for p in paths:
            key, signer = key_from_file(p)
            if signer is None:
                raise TrustError(f"{p} is a public key: signing needs a private key (.key)")
            if key.keyid not in allowed:
                raise TrustError(f"{p} (key {key.keyid[:12]}) is not a targets key of the "
                                 "root in force")
            if any(s.public_key.keyid == key.keyid for s in out):
                raise TrustError(f"{p} is the same key as another one given")
            out.append(signer)
        if not out:
            raise TrustError("give at least one private targets key")
        return out

    def _stored_lifetimes(self) -> Lifetimes:
        path = self.dir / "lifetimes.json"
        try:
            doc = json.loads(path.read_bytes())
        except FileNotFoundError:
            return Lifetimes()
        except (OSError, ValueError) as err:
            raise TrustError(f"{path} is unreadable: {err}") from None
        return Lifetimes.from_json(doc, path)

    # ------------------------------------------------------------------ reading
    @property
    def initialized(self) -> bool:
        return self.latest_version("root") is not None

    def latest_version(self, role: str) -> int | None:
        if role == "timestamp":
            return 1 if (self.meta_dir / "timestamp.json").is_file() else None
        versions = [int(m[1]) for p in self.meta_dir.glob(f"*.{role}.json")
                    if (m := _META_NAME.fullmatch(p.name))]
        return max(versions) if versions else None

    def path(self, role: str, version: int | None = None) -> Path:
        if role == "timestamp":
            return self.meta_dir / "timestamp.json"
        if version is None:
            version = self.latest_version(role)
            if version is None:
                raise TrustError(f"no {role} metadata in {self.meta_dir}: run raccon fleet "
                                 "trust-init first")
        return self.meta_dir / f"{version}.{role}.json"

    def read(self, role: str, version: int | None = None) -> Metadata[Any]:
        path = self.path(role, version)
        try:
            return Metadata.from_bytes(path.read_bytes())
        except FileNotFoundError:
            raise TrustError(f"no {role} metadata at {path}: run raccon fleet trust-init "
                             "first") from None
        except (OSError, DeserializationError) as err:
            raise TrustError(f"{path} is unreadable: {err}") from None

    def root_md(self) -> Metadata[Root]:
        md: Metadata[Root] = self.read("root")
        return md

    def role_keyids(self, role: str) -> list[str]:
        return list(self.root_md().signed.roles[role].keyids)

    # -------------------------------------------- python-tuf's Repository interface
    def open(self, role: str) -> Metadata[Any]:
        if role in OFFLINE_ROLES or self.latest_version(role) is not None:
            return self.read(role)
        self._fresh.add(role)  # the first snapshot or timestamp of the repository
        expires = self.clock() + self.lifetimes.of(role)
        signed: Signed
        if role == "snapshot":
            signed = Snapshot(expires=expires, meta=deepcopy(self.targets_infos))
        else:
            signed = Timestamp(expires=expires, snapshot_meta=self.snapshot_info)
        return Metadata(signed)

    def close(self, role: str, md: Metadata[Any]) -> None:
        if role not in ONLINE_ROLES:
            raise AssertionError(f"{role} is threshold-signed, not closed with one key")
        if role in self._fresh:
            self._fresh.discard(role)
        else:
            md.signed.version += 1
        md.signed.expires = self.clock() + self.lifetimes.of(role)
        md.sign(self.online_signer(role))
        self._write(role, md)
        if role == "snapshot":
            self._prune_snapshots(md.signed.version)

    @property
    def targets_infos(self) -> dict[str, MetaFile]:
        version = self.latest_version("targets")
        if version is None:
            raise TrustError("no targets metadata is in force yet")
        return {"targets.json": MetaFile(version=version)}

    @property
    def snapshot_info(self) -> MetaFile:
        version = self.latest_version("snapshot")
        if version is None:
            raise TrustError("no snapshot metadata yet")
        data = self.path("snapshot", version).read_bytes()
        return MetaFile(version=version, length=len(data),
                        hashes={"sha256": hashlib.sha256(data).hexdigest()})

    # ------------------------------------------------------------------ keys
    def online_signer(self, role: str) -> Signer:
        """The online key of ``role`` (read again whenever its file changed: a rotation by
        another process takes effect in a running server)."""
        path = self.keys_dir / f"{role}.key"
        try:
            st = path.stat()
        except OSError:
            raise TrustError(f"the {role} key {path} is missing: the server signs {role} "
                             "metadata with it") from None
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size)
        cached = self._online.get(role)
        if cached is None or cached[0] != stamp:
            key, signer = key_from_file(path)
            if signer is None:
                raise TrustError(f"{path} is not a private key")
            self._online[role] = (stamp, signer)
            cached = self._online[role]
        signer = cached[1]
        if signer.public_key.keyid not in self.role_keyids(role):
            raise TrustError(f"{path} is not a {role} key of the root in force")
        return signer

    def _new_online_keys(self) -> dict[str, Key]:
        """New snapshot and timestamp keys as ``keys/next-ROLE.key``; they take over only
        with :meth:`_activate_online_keys`, once the root naming them is written."""
        self.keys_dir.mkdir(parents=True, exist_ok=True)
        made = {}
        for role in ONLINE_ROLES:
            for ext in ("key", "pub"):
                (self.keys_dir / f"next-{role}.{ext}").unlink(missing_ok=True)
            _, pub = signing.generate_keypair(self.keys_dir, f"next-{role}")
            made[role] = key_from_file(pub)[0]
        return made

    def _activate_online_keys(self) -> None:
        """``next-ROLE`` keys become the online keys; the old ones stay as ``retired-*``."""
        for role in ONLINE_ROLES:
            for ext in ("key", "pub"):
                old = self.keys_dir / f"{role}.{ext}"
                if old.exists():
                    n = len(list(self.keys_dir.glob(f"retired-*-{role}.{ext}"))) + 1
                    old.rename(self.keys_dir / f"retired-{n}-{role}.{ext}")
                (self.keys_dir / f"next-{role}.{ext}").rename(old)
        self._online.clear()

    def _drop_next_online_keys(self) -> None:
        for p in self.keys_dir.glob("next-*"):
            p.unlink(missing_ok=True)

    # ------------------------------------------------------------------ init
    def init(self, root_keys: list[Path], root_threshold: int, targets_keys: list[Path],
             targets_threshold: int,
             release: tuple[int, str, dict[str, Path], str] | None = None) -> Proposal:
        """Root version 1 (signed now by the private root keys given), new online keys, and
        targets version 1 proposed (complete if enough private targets keys were given):
        empty, or naming ``release`` (version, model version, files, public source)."""
        with self.locked():
            if self.initialized:
                raise TrustError(f"{self.meta_dir} already holds a root; change it with "
                                 "raccon fleet rotate-root")
            rkeys, rsigners = keys_from_files(root_keys, "--root-key")
            tkeys, tsigners = keys_from_files(targets_keys, "--targets-key")
            _check_threshold("--root-threshold", root_threshold, len(rkeys))
            _check_threshold("--targets-threshold", targets_threshold, len(tkeys))
            if len(rsigners) < root_threshold:
                raise TrustError(f"root version 1 needs {root_threshold} signatures: give at "
                                 f"least {root_threshold} private root keys (.key), got "
                                 f"{len(rsigners)}")
            self.meta_dir.mkdir(parents=True, exist_ok=True)
            self.targets_dir.mkdir(exist_ok=True)
            write_durably(self.dir / "lifetimes.json",
                          json.dumps(self.lifetimes.to_json(), indent=1).encode(), self.tmp)
            online = self._new_online_keys()
            root = Root(expires=self.clock() + self.lifetimes.root, consistent_snapshot=True)
            for k in rkeys:
                root.add_key(k, "root")
            for k in tkeys:
                root.add_key(k, "targets")
            for role, k in online.items():
                root.add_key(k, role)
            root.roles["root"].threshold = root_threshold
            root.roles["targets"].threshold = targets_threshold
            md = Metadata(root)
            for s in rsigners:
                md.sign(s, append=True)
            root.verify_delegate("root", md.signed_bytes, md.signatures)
            self._write("root", md)
            self._activate_online_keys()
            if release is not None:
                return self.propose_release(*release, tsigners, {})
            targets = Targets(version=1, expires=self.clock() + self.lifetimes.targets)
            return self._propose(Metadata(targets), None, {}, tsigners)

    # ------------------------------------------------------------------ targets
    def pending(self) -> Proposal | None:
        path = self.dir / "proposal.json"
        if not path.is_file():
            return None
        try:
            doc = json.loads(path.read_bytes())
            md: Metadata[Targets] = Metadata.from_dict(doc["targets"])
        except (OSError, ValueError, KeyError, TypeError, DeserializationError) as err:
            raise TrustError(f"{path} is unreadable ({err}); remove it with raccon fleet "
                             "withdraw") from None
        return self._judge(Proposal(md, doc.get("release"), doc.get("record") or {}))

    def propose_release(self, version: int, model_version: str, files: dict[str, Path],
                        source: str, signers: list[Signer], record: dict[str, Any]
                        ) -> Proposal:
        """Targets naming release ``version`` (its files already in ``STORE/models/N``)."""
        with self.locked():
            self.refuse_pending()
            release = {"version": version, "model_version": model_version,
                       "files": sorted(files), "source": source}
            data = signing.canonical_json(release)
            self.targets_dir.mkdir(parents=True, exist_ok=True)
            pointer = self.targets_dir / f"{hashlib.sha256(data).hexdigest()}.{RELEASE}"
            if not pointer.exists():
                write_durably(pointer, data, self.tmp)
            targets = Targets(version=self._next_targets_version(),
                              expires=self.clock() + self.lifetimes.targets)
            targets.targets[RELEASE] = TargetFile.from_data(RELEASE, data)
            for name, path in sorted(files.items()):
                tf = TargetFile.from_file(f"models/{version}/{name}", str(path))
                targets.targets[tf.path] = tf
            return self._propose(Metadata(targets), release, record, signers)

    def propose_renewal(self, signers: list[Signer]) -> Proposal:
        """The targets in force again, with a new expiry (offline keys must sign it)."""
        with self.locked():
            self.refuse_pending()
            current = self.read("targets").signed
            targets = Targets(version=self._next_targets_version(),
                              expires=self.clock() + self.lifetimes.targets,
                              targets=deepcopy(current.targets))
            return self._propose(Metadata(targets), None, {}, signers)

    def approve(self, signers: list[Signer]) -> Proposal:
        """Add signatures to the pending proposal; publish it once they reach the threshold."""
        with self.locked():
            prop = self.pending()
            if prop is None:
                raise TrustError("nothing is waiting for approval")
            for s in signers:
                if s.public_key.keyid in prop.signed_by:
                    raise TrustError(f"key {s.public_key.keyid[:12]} has signed this proposal "
                                     "already: another targets key must approve it")
            return self._propose(prop.metadata, prop.release, prop.record, signers)

    def withdraw(self) -> Proposal | None:
        with self.locked():
            prop = self.pending()
            (self.dir / "proposal.json").unlink(missing_ok=True)
            return prop

    def refuse_pending(self) -> None:
        prop = self.pending()
        if prop is not None:
            raise TrustError(f"a proposal is waiting ({prop.describe()}): approve it with "
                             "raccon fleet approve, or withdraw it with raccon fleet withdraw")

    def _next_targets_version(self) -> int:
        return (self.latest_version("targets") or 0) + 1

    def _judge(self, prop: Proposal) -> Proposal:
        root = self.root_md().signed
        result = root.get_verification_result("targets", prop.metadata.signed_bytes,
                                               prop.metadata.signatures)
        prop.signed_by, prop.threshold = sorted(result.signed), result.threshold
        return prop

    def _propose(self, md: Metadata[Targets], release: dict[str, Any] | None,
                 record: dict[str, Any], signers: list[Signer]) -> Proposal:
        allowed = set(self.role_keyids("targets"))
        for s in signers:
            if s.public_key.keyid not in allowed:
                raise TrustError(f"key {s.public_key.keyid[:12]} is not a targets key of the "
                                 "root in force")
            md.sign(s, append=True)
        prop = self._judge(Proposal(md, release, record))
        if not prop.complete:
            doc = {"targets": md.to_dict(), "release": release, "record": record}
            write_durably(self.dir / "proposal.json", json.dumps(doc, indent=1).encode(),
                          self.tmp)
            return prop
        if md.signed.version != self._next_targets_version():
            raise TrustError(f"the proposal is targets v{md.signed.version} but v"
                             f"{self._next_targets_version()} is next; withdraw it")
        if md.signed.is_expired(self.clock()):
            raise TrustError(f"the proposal expired at {md.signed.expires}; withdraw it")
        self._write("targets", md)
        (self.dir / "proposal.json").unlink(missing_ok=True)
        self.do_snapshot()
        self.do_timestamp()
        return prop

    # ------------------------------------------------------------------ root
    def rotate_root(self, signer_files: list[Path], root_keys: list[Path] | None = None,
                    root_threshold: int | None = None, targets_keys: list[Path] | None = None,
                    targets_threshold: int | None = None, rotate_online: bool = False
                    ) -> tuple[int, Proposal | None]:
        """Root version N+1 with the keys and thresholds given (the rest unchanged), signed
        with the private keys in ``signer_files``: a threshold of the old root keys and of
        the new ones must be among them. New targets keys need the targets signed again:
        that renewal is proposed (and published if the new targets keys given suffice)."""
        with self.locked():
            old_md = self.root_md()
            old = old_md.signed
            new = deepcopy(old)
            new.version = old.version + 1
            new.expires = self.clock() + self.lifetimes.root
            for role, files, threshold in (("root", root_keys, root_threshold),
                                           ("targets", targets_keys, targets_threshold)):
                if files:
                    keys, _ = keys_from_files(files, f"--{role}-key")
                    for kid in list(new.roles[role].keyids):
                        new.revoke_key(kid, role)
                    for k in keys:
                        new.add_key(k, role)
                if threshold is not None:
                    new.roles[role].threshold = threshold
                _check_threshold(f"--{role}-threshold", new.roles[role].threshold,
                                 len(new.roles[role].keyids))
            online = self._new_online_keys() if rotate_online else {}
            try:
                for role, k in online.items():
                    for kid in list(new.roles[role].keyids):
                        new.revoke_key(kid, role)
                    new.add_key(k, role)
                _, signers = keys_from_files(signer_files, "--sign-key")
                md = Metadata(new)
                wanted = set(old.roles["root"].keyids) | set(new.roles["root"].keyids)
                tsigners = []
                for s in signers:
                    if s.public_key.keyid in wanted:
                        md.sign(s, append=True)
                    if s.public_key.keyid in new.roles["targets"].keyids:
                        tsigners.append(s)
                for who, root in (("old", old), ("new", new)):
                    got = root.get_verification_result("root", md.signed_bytes,
                                                       md.signatures)
                    if not got:
                        raise TrustError(
                            f"root v{new.version} has {len(got.signed)} signatures by the "
                            f"{who} root's keys and needs {got.threshold}: give more of its "
                            "private keys with --sign-key")
                self._write("root", md)
            except BaseException:
                self._drop_next_online_keys()
                raise
            if online:
                self._activate_online_keys()
            prop = None
            if set(new.roles["targets"].keyids) != set(old.roles["targets"].keyids) \
                    or new.roles["targets"].threshold != old.roles["targets"].threshold:
                pending = self.pending()
                if pending is not None:  # its signatures may no longer count
                    (self.dir / "proposal.json").unlink()
                current = self.read("targets").signed
                renewal = Targets(version=self._next_targets_version(),
                                  expires=self.clock() + self.lifetimes.targets,
                                  targets=deepcopy(current.targets))
                prop = self._propose(Metadata(renewal), None, {}, tsigners)
            self.do_snapshot(force=True)  # signed by the online keys the new root names
            self.do_timestamp(force=True)
            return new.version, prop

    # ------------------------------------------------------------------ online
    def refresh_online(self) -> bool:
        """Sign snapshot and timestamp again once half their lifetime has passed (the
        server calls this before it answers for the timestamp). True if it renewed."""
        if self.latest_version("snapshot") is None:
            return False
        now = self.clock()

        def due(role: str) -> bool:
            return self.read(role).signed.expires - now < self.lifetimes.of(role) / 2

        if not (due("timestamp") or due("snapshot")):
            return False
        with self.locked():
            if due("snapshot"):
                self.do_snapshot(force=True)
                self.do_timestamp(force=True)
            elif due("timestamp"):
                self.do_timestamp(force=True)
        return True

    def expiries(self) -> dict[str, str]:
        """When each role's metadata in force expires (for ``raccon fleet status``)."""
        out = {}
        for role in ("root", "targets", "snapshot", "timestamp"):
            if self.latest_version(role) is not None:
                out[role] = signing.utc_iso(self.read(role).signed.expires)
        return out

    # ------------------------------------------------------------------ serving
    def metadata_file(self, name: str) -> Path | None:
        """The file the server answers ``GET .../metadata/NAME`` with, or None."""
        if not _META_NAME.fullmatch(name):
            return None
        path = self.meta_dir / name
        return path if path.is_file() else None

    def target_file(self, path: str, models_dir: Path) -> Path | None:
        """The file for a (hash-prefixed) target path, or None; a model file is served only
        if its content has the hash asked for."""
        if m := _RELEASE_TARGET.fullmatch(path):
            p = self.targets_dir / path
            return p if p.is_file() else None
        if not (m := _MODEL_TARGET.fullmatch(path)):
            return None
        version, digest, name = int(m[1]), m[2], m[3]
        p = Path(models_dir) / str(version) / name
        try:
            st = p.stat()
        except OSError:
            return None
        k = (str(p), st.st_mtime_ns, st.st_size)
        if k not in self._hashes:
            self._hashes[k] = signing.file_info(p)["sha256"]
        return p if self._hashes[k] == digest else None

    # ------------------------------------------------------------------ migration
    def write_handover(self, legacy_key: Path) -> Path:
        """``handover.json``: root version 1's hash and length, signed by the fleet's earlier
        single key, for vehicles provisioned with only its public key."""
        key = signing.load_private_key(legacy_key)
        data = self.path("root", 1).read_bytes()
        now = self.clock()
        signed = signing.build_handover(data, 1, created=now, expires=now + self.lifetimes.root)
        doc = signing.sign_metadata(signed, key)
        path = self.dir / "handover.json"
        write_durably(path, json.dumps(doc, indent=1).encode(), self.tmp)
        return path

    # ------------------------------------------------------------------ files
    def _write(self, role: str, md: Metadata[Any]) -> None:
        self.meta_dir.mkdir(parents=True, exist_ok=True)
        data = md.to_bytes(JSONSerializer(compact=False))
        write_durably(self.path(role, md.signed.version), data, self.tmp)

    def _prune_snapshots(self, latest: int) -> None:
        for p in self.meta_dir.glob("*.snapshot.json"):
            m = _META_NAME.fullmatch(p.name)
            if m and int(m[1]) <= latest - KEEP_SNAPSHOTS:
                p.unlink(missing_ok=True)


def _check_threshold(option: str, threshold: int, n_keys: int) -> None:
    if not 1 <= threshold <= n_keys:
        raise TrustError(f"{option}: got {threshold}; must be between 1 and the number of "
                         f"keys ({n_keys})")


def iter_proposal_lines(prop: Proposal) -> Iterator[str]:
    """What a signer should read before approving: the release and each file's hash."""
    yield prop.describe()
    for path, tf in sorted(prop.metadata.signed.targets.items()):
        yield f"  {path}: {tf.length} bytes, sha256 {tf.hashes.get('sha256', '?')}"


__all__ = ["FleetRepository", "Lifetimes", "Proposal", "RELEASE", "TrustError",
           "UnsignedMetadataError", "iter_proposal_lines", "key_from_file", "keys_from_files"]
