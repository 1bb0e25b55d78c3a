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
from tuf.api.exceptions import LengthOrHashMismatchError, UnsignedMetadataError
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
from raccon.fleet.store import StoreBusy, fsync_path, write_durably

RELEASE = "release.json"
PROPOSAL = "proposal.json"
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


class RepositoryBusy(TrustError):
    """Another writer holds the repository (only raised when not waiting for it)."""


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
    release: dict[str, Any] | None  # the signed release.json it names (None: no release)
    record: dict[str, Any] = field(default_factory=dict)  # for the versions table (unsigned:
    #                                  administrators' notes; version and model are the signed)
    signed_by: list[str] = field(default_factory=list)  # key ids, valid ones
    threshold: int = 1
    renewal: bool = False  # names the release already in force
    release_json: bytes = b""  # the release file's bytes (its hash is in the targets)

    @property
    def complete(self) -> bool:
        return len(self.signed_by) >= self.threshold

    @property
    def digest(self) -> str:
        """SHA-256 of the signed bytes: what an approver saw is what gets signed."""
        return hashlib.sha256(self.metadata.signed_bytes).hexdigest()

    def describe(self) -> str:
        what = ("targets without a release" if self.release is None else
                f"renewal of version {self.release['version']}" if self.renewal else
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
                 lock: Callable[..., AbstractContextManager[Any]] | None = None) -> None:
        from raccon.fleet.db import utc_now

        self.dir = Path(store_root) / "tuf"
        self.meta_dir = self.dir / "metadata"
        self.targets_dir = self.dir / "targets"
        self.keys_dir = self.dir / "keys"
        self.tmp = Path(store_root) / "tmp"
        self.clock = now or utc_now
        if targets_days is not None and not targets_days > 0:
            raise TrustError(f"targets expiry: got {targets_days} days; must be positive")
        self._given, self._targets_days = lifetimes, targets_days
        self._stored: tuple[tuple[int, int, int] | None, Lifetimes] | None = None
        self._outer_lock = lock or (lambda blocking=True: nullcontext())
        self._rlock = threading.RLock()
        self._depth = 0
        self._fresh: tuple[tuple[tuple[str, int, int, int], ...], datetime] | None = None
        self._online: dict[str, tuple[tuple[int, int, int, int], Signer]] = {}
        self._hashes: dict[tuple[str, int, int], str] = {}

    @property
    def lifetimes(self) -> Lifetimes:
        """Those given, else the store's (``tuf/lifetimes.json``, read again when it
        changes: a server started before ``trust-init`` signs with the lifetimes chosen)."""
        life = self._given or self._stored_lifetimes()
        if self._targets_days is not None:
            life = replace(life, targets=timedelta(days=self._targets_days))
        return life

    @contextmanager
    def locked(self, blocking: bool = True) -> Iterator[None]:
        """Hold the repository (reentrant within this process; across processes through
        the lock given at construction). ``blocking=False``: :class:`RepositoryBusy` at
        once if another holds it."""
        if not self._rlock.acquire(blocking=blocking):
            raise RepositoryBusy("another thread is writing the repository")
        try:
            try:
                outer = self._outer_lock(blocking) if self._depth == 0 else nullcontext()
                outer.__enter__()
            except StoreBusy as err:
                raise RepositoryBusy(str(err)) from None
            self._depth += 1
            try:
                if self._depth == 1:
                    self._repair()
                yield
            finally:
                self._depth -= 1
                outer.__exit__(None, None, None)
        finally:
            self._rlock.release()

    def signers(self, paths: Iterable[Path], allow_none: bool = False) -> list[Signer]:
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
        if not out and not allow_none:
            raise TrustError("give at least one private targets key")
        return out

    def _repair(self, fallback: tuple[int, int] | None = None) -> None:
        """Remove targets and snapshot versions the timestamp does not reach: a publish
        that stopped (a crash, a power loss, an error) after writing them and before the
        timestamp. Vehicles never saw them; the proposal that made them is still there.
        A timestamp naming a snapshot that is not there (forged) reaches nothing we can
        tell: then ``fallback`` (snapshot, targets) versions are kept, and those above go,
        or, without one, everything stays (rotate the online keys)."""
        if self.latest_version("timestamp") is None:
            reach_snapshot, reach_targets = 0, 0
        else:
            try:
                ts = self.read("timestamp").signed
                reach_snapshot = ts.snapshot_meta.version
                snap = self.read("snapshot", reach_snapshot).signed
                reach_targets = snap.meta["targets.json"].version
            except (TrustError, KeyError):
                if fallback is None:
                    return
                reach_snapshot, reach_targets = fallback
        for role, reach in (("snapshot", reach_snapshot), ("targets", reach_targets)):
            for p in self.meta_dir.glob(f"*.{role}.json"):
                m = _META_NAME.fullmatch(p.name)
                if m and int(m[1]) > reach:
                    p.unlink(missing_ok=True)

    def _stored_lifetimes(self) -> Lifetimes:
        path = self.dir / "lifetimes.json"
        try:
            st = path.stat()
            stamp: tuple[int, int, int] | None = (st.st_ino, st.st_mtime_ns, st.st_size)
        except FileNotFoundError:
            stamp = None
        if self._stored is not None and self._stored[0] == stamp:
            return self._stored[1]
        if stamp is None:
            life = Lifetimes()
        else:
            try:
                doc = json.loads(path.read_bytes())
            except (OSError, ValueError) as err:
                raise TrustError(f"{path} is unreadable: {err}") from None
            life = Lifetimes.from_json(doc, path)
        self._stored = (stamp, life)
        return life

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
        # the first snapshot or timestamp of the repository (version 1)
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
        if self.latest_version(role) is not None:  # else the first one, version 1
            md.signed.version += 1
        md.signed.expires = self.clock() + self.lifetimes.of(role)
        md.sign(self.online_signer(role))
        self._write(role, md)
        if role == "snapshot":
            self._prune_snapshots(md.signed.version)

    @property
    def targets_infos(self) -> dict[str, MetaFile]:
        """The newest targets version that the root's targets keys signed: the online
        snapshot key never vouches for targets written by anyone else."""
        root = self.root_md().signed
        versions = sorted((int(m[1]) for p in self.meta_dir.glob("*.targets.json")
                           if (m := _META_NAME.fullmatch(p.name))), reverse=True)
        for version in versions:
            md = self.read("targets", version)
            if root.get_verification_result("targets", md.signed_bytes, md.signatures):
                return {"targets.json": MetaFile(version=version)}
        raise TrustError("no targets metadata signed by the targets keys is in force yet")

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
        another process takes effect in a running server). A rotation interrupted after
        its root was written left the new key as ``next-ROLE``: it takes over here."""
        path = self.keys_dir / f"{role}.key"
        if self._recover_online_key(role):
            self._online.pop(role, None)
        try:
            st = path.stat()
        except OSError:
            raise TrustError(f"the {role} key {path} is missing: the server signs {role} "
                             "metadata with it") from None
        stamp = (st.st_ino, st.st_mtime_ns, st.st_size, st.st_mode)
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

    def _recover_online_key(self, role: str) -> bool:
        """Activate ``next-ROLE.key`` if the root in force names it (it was written; the
        renames were not, or not all)."""
        nxt = self.keys_dir / f"next-{role}.key"
        if not nxt.is_file() or not self.initialized:
            return False
        if key_from_file(nxt)[0].keyid not in self.role_keyids(role):
            return False
        self._activate_online_keys((role,))
        return True

    def _new_online_keys(self) -> dict[str, Key]:
        """New snapshot and timestamp keys as ``keys/next-ROLE.key``; they take over only
        with :meth:`_activate_online_keys`, once the root naming them is written."""
        self.keys_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        made = {}
        for role in ONLINE_ROLES:
            for ext in ("key", "pub"):
                (self.keys_dir / f"next-{role}.{ext}").unlink(missing_ok=True)
            _, pub = signing.generate_keypair(self.keys_dir, f"next-{role}")
            made[role] = key_from_file(pub)[0]
        return made

    def _activate_online_keys(self, roles: Iterable[str] = ONLINE_ROLES) -> None:
        """``next-ROLE`` keys become the online keys; the old ones stay as ``retired-N-*``
        (a new number each time, never overwritten)."""
        for role in roles:
            used = [int(m[1]) for p in self.keys_dir.glob(f"retired-*-{role}.*")
                    if (m := re.fullmatch(rf"retired-(\d+)-{role}\.(key|pub)", p.name))]
            n = max(used, default=0) + 1
            for ext in ("key", "pub"):
                old = self.keys_dir / f"{role}.{ext}"
                nxt = self.keys_dir / f"next-{role}.{ext}"
                if not nxt.exists():
                    continue
                if old.exists():
                    old.rename(self.keys_dir / f"retired-{n}-{role}.{ext}")
                nxt.rename(old)
        fsync_path(self.keys_dir)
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
            return self._propose(Metadata(targets), {}, tsigners)

    # ------------------------------------------------------------------ targets
    def pending(self) -> Proposal | None:
        """The proposal waiting, judged against the root in force. What it publishes is
        read from its signed targets (the release file named there, checked against its
        signed hash), never from the proposal file's notes."""
        path = self.dir / PROPOSAL
        if not path.is_file():
            return None
        try:
            doc = json.loads(path.read_bytes())
        except (OSError, ValueError) as err:
            raise TrustError(f"{path} is unreadable ({err}); remove it with raccon fleet "
                             "withdraw") from None
        return self._judge(proposal_from_doc(doc, self.targets_dir, str(path)))

    def has_proposal(self) -> bool:
        return (self.dir / PROPOSAL).is_file()

    def release_in_force(self) -> dict[str, Any] | None:
        """The signed release the targets in force name (None before the first)."""
        if self.latest_version("targets") is None:
            return None
        release, _ = signed_release(self.targets_in_force(), self.targets_dir,
                                    "the targets in force")
        return release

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
            return self._propose(Metadata(targets), record, signers)

    def propose_renewal(self, signers: list[Signer]) -> Proposal:
        """The targets in force again, with a new expiry (offline keys must sign it)."""
        with self.locked():
            self.refuse_pending()
            return self._propose(self._renewal(), {}, signers)

    def approve(self, signers: list[Signer], signed_file: Path | None = None,
                expect: str | None = None) -> Proposal:
        """Add signatures to the pending proposal (by ``signers``, and those that
        :func:`sign_proposal_file` added offline to a copy, ``signed_file``: only valid
        ones by targets keys that have not signed yet); publish it once they reach the
        threshold. ``expect``: the SHA-256 of the signed bytes shown to the approver; a
        proposal that changed since is refused."""
        with self.locked():
            prop = self.pending()
            if prop is None:
                raise TrustError("nothing is waiting for approval")
            if expect is not None and prop.digest != expect:
                raise TrustError("the proposal waiting is not the one shown (it was withdrawn "
                                 "and another proposed meanwhile): nothing was signed")
            for s in signers:
                if s.public_key.keyid in prop.signed_by:
                    raise TrustError(f"key {s.public_key.keyid[:12]} has signed this proposal "
                                     "already: another targets key must approve it")
            if signed_file is not None:
                try:
                    theirs = Metadata.from_dict(json.loads(Path(signed_file).read_bytes())[
                        "targets"])
                except (OSError, ValueError, KeyError, TypeError, DeserializationError) as err:
                    raise TrustError(f"{signed_file} is not a proposal file: {err}") from None
                if theirs.signed_bytes != prop.metadata.signed_bytes:
                    raise TrustError(f"{signed_file} holds another proposal than the one "
                                     "waiting: refusing its signatures")
                root = self.root_md().signed
                valid = root.get_verification_result("targets", theirs.signed_bytes,
                                                     theirs.signatures).signed
                added = [k for k in valid if k not in prop.metadata.signatures]
                if not added:
                    raise TrustError(f"{signed_file} adds no valid signature by a targets key "
                                     "that has not signed yet")
                for k in added:
                    prop.metadata.signatures[k] = theirs.signatures[k]
            elif not signers and not prop.complete:
                raise TrustError("give --key (a private targets key) or --signed (a copy of "
                                 "the proposal signed offline)")
            return self._propose(prop.metadata, prop.record, signers)

    def withdraw(self) -> Proposal | None:
        with self.locked():
            prop = self.pending()
            (self.dir / PROPOSAL).unlink(missing_ok=True)
            return prop

    def refuse_pending(self) -> None:
        prop = self.pending()
        if prop is not None:
            raise TrustError(f"a proposal is waiting ({prop.describe()}): approve it with "
                             "raccon fleet approve, or withdraw it with raccon fleet withdraw")

    def names_release(self, version: int) -> bool:
        """Whether any targets version written names files of release ``version``."""
        prefix = f"models/{version}/"
        for p in self.meta_dir.glob("*.targets.json"):
            try:
                md: Metadata[Targets] = Metadata.from_bytes(p.read_bytes())
            except (OSError, DeserializationError):
                return True  # cannot tell: keep the files
            if any(path.startswith(prefix) for path in md.signed.targets):
                return True
        return False

    def targets_in_force(self, root: Root | None = None) -> Metadata[Targets]:
        """The newest targets metadata, refused unless the threshold of targets keys of
        ``root`` (default: the root in force) signed it: nothing unsigned on disk is ever
        signed again or taken as the release in force."""
        md: Metadata[Targets] = self.read("targets")
        root = root or self.root_md().signed
        got = root.get_verification_result("targets", md.signed_bytes, md.signatures)
        if not got:
            raise TrustError(f"{self.path('targets', md.signed.version)} has {len(got.signed)} "
                             f"valid signatures and needs {got.threshold}: it is not the "
                             "targets the fleet signed (remove it, or withdraw)")
        return md

    def _renewal(self, base: Metadata[Targets] | None = None) -> Metadata[Targets]:
        current = (base or self.targets_in_force()).signed
        return Metadata(Targets(version=self._next_targets_version(),
                                expires=self.clock() + self.lifetimes.targets,
                                targets=deepcopy(current.targets)))

    def _next_targets_version(self) -> int:
        return (self.latest_version("targets") or 0) + 1

    def _judge(self, prop: Proposal) -> Proposal:
        root = self.root_md().signed
        result = root.get_verification_result("targets", prop.metadata.signed_bytes,
                                               prop.metadata.signatures)
        prop.signed_by, prop.threshold = sorted(result.signed), result.threshold
        if prop.release is not None and self.latest_version("targets") is not None:
            current = self.read("targets").signed.targets.get(RELEASE)
            prop.renewal = current == prop.metadata.signed.targets.get(RELEASE)
        return prop

    def _propose(self, md: Metadata[Targets], record: dict[str, Any], signers: list[Signer]
                 ) -> Proposal:
        allowed = set(self.role_keyids("targets"))
        for s in signers:
            if s.public_key.keyid not in allowed:
                raise TrustError(f"key {s.public_key.keyid[:12]} is not a targets key of the "
                                 "root in force")
            md.sign(s, append=True)
        release, data = signed_release(md, self.targets_dir, "the proposal")
        if release is not None and record:  # the versions table says what was signed
            record = {**record, "version": release["version"],
                      "model_version": release["model_version"]}
        prop = self._judge(Proposal(md, release, record, release_json=data))

        def keep() -> None:
            write_durably(self.dir / PROPOSAL, json.dumps(proposal_doc(prop), indent=1)
                          .encode(), self.tmp)

        if not prop.complete:
            keep()
            return prop
        if md.signed.version != self._next_targets_version():
            raise TrustError(f"the proposal is targets v{md.signed.version} but v"
                             f"{self._next_targets_version()} is next; withdraw it")
        if md.signed.is_expired(self.clock()):
            raise TrustError(f"the proposal expired at {md.signed.expires}; withdraw it")
        try:
            for role in ONLINE_ROLES:  # refuse now rather than half-publish
                self.online_signer(role)
            self._publish_targets(md)
        except BaseException:
            keep()  # its signatures are not lost: approve it (with no key) once fixed
            raise
        (self.dir / PROPOSAL).unlink(missing_ok=True)
        return prop

    def _publish_targets(self, md: Metadata[Targets]) -> None:
        """Write targets N, then the snapshot naming it, then the timestamp naming that;
        vehicles see nothing until the timestamp is replaced, so on a failure before that
        the new targets and snapshot are removed again (the proposal stays)."""
        before = (self.latest_version("snapshot") or 0, self.latest_version("targets") or 0)
        self._write("targets", md)
        try:
            try:
                self.do_snapshot()
                self.do_timestamp()
            except ValueError as err:  # python-tuf: the timestamp or snapshot on disk is ahead
                raise TrustError(
                    f"the online metadata on disk is ahead of this repository ({err}): "
                    "something else signed it, a compromised snapshot or timestamp key? "
                    "Rotate them: raccon fleet rotate-root --rotate-online --sign-key ..."
                ) from None
        except BaseException:
            self._repair(before)  # what the timestamp does not reach goes (it may be written)
            raise

    # ------------------------------------------------------------------ root
    def rotate_root(self, signer_files: list[Path], root_keys: list[Path] | None = None,
                    root_threshold: int | None = None, targets_keys: list[Path] | None = None,
                    targets_threshold: int | None = None, rotate_online: bool = False
                    ) -> tuple[int, Proposal | None, Proposal | None]:
        """Root version N+1 with the keys and thresholds given (the rest unchanged), signed
        with the private keys in ``signer_files``: a threshold of the old root keys and of
        the new ones must be among them. New targets keys need the targets signed again:
        that renewal is proposed (and published if the new targets keys given suffice), and
        a proposal that was waiting is dropped. Returns (root version, the renewal, the
        dropped proposal). With nothing changed, it renews the root's expiry."""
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
                targets_change = (
                    set(new.roles["targets"].keyids) != set(old.roles["targets"].keyids)
                    or new.roles["targets"].threshold != old.roles["targets"].threshold)
                if targets_change and len(tsigners) < new.roles["targets"].threshold:
                    raise TrustError(
                        f"new targets keys: the targets in force must be signed again by "
                        f"{new.roles['targets'].threshold} of them in this command (give "
                        f"them with --sign-key; got {len(tsigners)}), or every vehicle "
                        "refuses the fleet's metadata until they are")
                # what the new keys sign: the targets in force, as the old root verifies them
                base = self.targets_in_force(old) if targets_change else None
                if not online:  # the online keys must be usable before anything is written
                    for role in ONLINE_ROLES:
                        self.online_signer(role)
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
            prop, dropped = None, None
            if base is not None and self.has_proposal():  # signed under the old targets keys
                try:
                    dropped = self.pending()
                except TrustError:
                    dropped = None
                (self.dir / PROPOSAL).unlink(missing_ok=True)
            if online:
                self._activate_online_keys()
                if base is not None:  # the renewal goes out with the fresh snapshot
                    renewal = self._renewal(base)
                    for s in tsigners:
                        renewal.sign(s, append=True)
                    prop = self._judge(Proposal(renewal, None, {}))
                    self._write("targets", renewal)
                self._restart_online()
            elif base is not None:
                prop = self._propose(self._renewal(base), {}, tsigners)
            else:
                self.do_snapshot(force=True)  # signed by the online keys the new root names
                self.do_timestamp(force=True)
            return new.version, prop, dropped

    def _restart_online(self) -> None:
        """Snapshot and timestamp signed afresh by new online keys, whatever the old ones
        signed: after a compromise they may name versions that never existed (vehicles drop
        their trusted timestamp and snapshot when those keys rotate, as TUF says)."""
        targets = self.targets_infos
        snap_version = (self.latest_version("snapshot") or 0) + 1
        snap = Metadata(Snapshot(version=snap_version, meta=deepcopy(targets),
                                 expires=self.clock() + self.lifetimes.snapshot))
        snap.sign(self.online_signer("snapshot"))
        self._write("snapshot", snap)
        self._prune_snapshots(snap_version)
        old = self.latest_version("timestamp")
        ts_version = 1 if old is None else self.read("timestamp").signed.version + 1
        ts = Metadata(Timestamp(version=ts_version, snapshot_meta=self.snapshot_info,
                                expires=self.clock() + self.lifetimes.timestamp))
        ts.sign(self.online_signer("timestamp"))
        self._write("timestamp", ts)

    # ------------------------------------------------------------------ online
    def refresh_online(self) -> bool:
        """Sign snapshot and timestamp again once half their lifetime has passed (the
        server calls this before it answers for the timestamp). True if it renewed."""
        if self.latest_version("snapshot") is None:
            return False
        now = self.clock()
        # every vehicle's sync asks: the answer is kept until a file changes or half a
        # lifetime passes, rather than parsed and verified again each time
        stamp = self._online_stamp()
        if self._fresh is not None and self._fresh[0] == stamp and now < self._fresh[1]:
            return False

        def due(role: str) -> bool:  # half its life gone, or not signed by the key in force
            md = self.read(role)
            if md.signed.expires - now < self.lifetimes.of(role) / 2:
                return True
            root = self.root_md().signed
            return not root.get_verification_result(role, md.signed_bytes, md.signatures)

        if not (due("timestamp") or due("snapshot")):
            self._fresh = (stamp, min(self.read(r).signed.expires - self.lifetimes.of(r) / 2
                                      for r in ONLINE_ROLES))
            return False
        self._fresh = None
        with self.locked(blocking=False):  # a publisher writes them anyway
            if due("snapshot"):
                self.do_snapshot(force=True)
                self.do_timestamp(force=True)
            elif due("timestamp"):
                self.do_timestamp(force=True)
        return True

    def _online_stamp(self) -> tuple[tuple[str, int, int, int], ...]:
        """Identity of the files the online metadata's freshness depends on."""
        out = []
        for p in (self.path("timestamp"), self.path("snapshot"), self.path("root"),
                  self.keys_dir / "snapshot.key", self.keys_dir / "timestamp.key",
                  self.dir / "lifetimes.json"):
            try:
                st = p.stat()
                out.append((p.name, st.st_ino, st.st_mtime_ns, st.st_size))
            except OSError:
                out.append((p.name, 0, 0, 0))
        return tuple(out)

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
            try:
                self._hashes[k] = signing.file_info(p)["sha256"]
            except OSError:
                return None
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


def signed_release(md: Metadata[Targets], targets_dir: Path, what: str
                   ) -> tuple[dict[str, Any] | None, bytes]:
    """The release file a targets metadata names, from ``targets_dir`` by its signed hash,
    checked against the signed length and hash, and parsed."""
    tf = md.signed.targets.get(RELEASE)
    if tf is None:
        return None, b""
    digest = tf.hashes.get("sha256", "")
    path = Path(targets_dir) / f"{digest}.{RELEASE}"
    try:
        data = path.read_bytes()
        tf.verify_length_and_hashes(data)
        release = json.loads(data)
    except (OSError, ValueError, LengthOrHashMismatchError) as err:
        raise TrustError(f"{what} names a release file {path} that is missing or not the "
                         f"one signed: {err}") from None
    _check_release(release, str(path))
    return release, data


def _check_release(release: Any, where: str) -> None:
    if not isinstance(release, dict) or not isinstance(release.get("version"), int) \
            or not isinstance(release.get("model_version"), str) \
            or not isinstance(release.get("files"), list):
        raise TrustError(f"{where} is not a release (version, model_version, files)")


def proposal_doc(prop: Proposal) -> dict[str, Any]:
    """The proposal file: the targets with their signatures, the release file's bytes (so
    it can be checked and signed offline), and the unsigned notes for the versions table."""
    return {"targets": prop.metadata.to_dict(), "release_json": prop.release_json.decode(),
            "record": prop.record}


def proposal_from_doc(doc: Any, targets_dir: Path | None, where: str) -> Proposal:
    """A proposal file read back; the release from the file's own copy when ``targets_dir``
    is None (offline), else from the store, each checked against the signed hash."""
    try:
        md: Metadata[Targets] = Metadata.from_dict(deepcopy(doc["targets"]))
        data = str(doc.get("release_json", "")).encode()
        record = dict(doc.get("record") or {})
    except (KeyError, TypeError, ValueError, DeserializationError) as err:
        raise TrustError(f"{where} is not a proposal file ({err}); remove it with raccon "
                         "fleet withdraw") from None
    if not isinstance(md.signed, Targets):
        raise TrustError(f"{where} holds {md.signed.type} metadata, not targets")
    if targets_dir is None:
        tf = md.signed.targets.get(RELEASE)
        release = None
        if tf is not None:
            try:
                tf.verify_length_and_hashes(data)
                release = json.loads(data)
            except (ValueError, LengthOrHashMismatchError) as err:
                raise TrustError(f"{where}: the release it carries is not the one its "
                                 f"targets sign ({err})") from None
            _check_release(release, where)
    else:
        release, data = signed_release(md, targets_dir, where)
    return Proposal(md, release, record, release_json=data)


def sign_proposal_file(path: Path, key_files: list[Path]) -> Proposal:
    """Sign a copy of ``STORE/tuf/proposal.json`` on an offline machine (no store needed):
    each key's signature is added; ``raccon fleet approve --signed FILE`` brings them back."""
    path = Path(path)
    try:
        doc = json.loads(path.read_bytes())
    except (OSError, ValueError) as err:
        raise TrustError(f"cannot read the proposal {path}: {err}") from None
    prop = proposal_from_doc(doc, None, str(path))
    for key_file in key_files:
        _, signer = key_from_file(key_file)
        if signer is None:
            raise TrustError(f"{key_file} is a public key: signing needs a private key")
        prop.metadata.sign(signer, append=True)
    write_durably(path, json.dumps(proposal_doc(prop), indent=1).encode(), path.parent)
    return prop


def _check_threshold(option: str, threshold: int, n_keys: int) -> None:
    if not 1 <= threshold <= n_keys:
        raise TrustError(f"{option}: got {threshold}; must be between 1 and the number of "
                         f"keys ({n_keys})")


def iter_proposal_lines(prop: Proposal) -> Iterator[str]:
    """What a signer should read before approving, all of it signed content: the release,
    each file's hash, the expiry."""
    yield prop.describe()
    if prop.release is not None:
        yield f"  release: {json.dumps(prop.release, sort_keys=True)}"
    for path, tf in sorted(prop.metadata.signed.targets.items()):
        yield f"  {path}: {tf.length} bytes, sha256 {tf.hashes.get('sha256', '?')}"
    yield f"  expires {prop.metadata.signed.expires:%Y-%m-%dT%H:%M:%SZ}"


__all__ = ["FleetRepository", "Lifetimes", "Proposal", "RELEASE", "RepositoryBusy", "TrustError",
           "UnsignedMetadataError", "iter_proposal_lines", "key_from_file", "keys_from_files",
           "sign_proposal_file"]
