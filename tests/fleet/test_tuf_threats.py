"""The Update Framework's threats against the fleet's model updates, each played against a
real fleet server on loopback (``raccon fleet serve`` in a child process, which serves
straight from its store on disk): arbitrary software, rollback, indefinite freeze, endless
data, mix-and-match, a compromised targets key, a compromised timestamp key, root rotation,
the migration from the earlier single-key format, and the vehicle CLI's test clock.

The attacker controls the server (or a mirror of it): it rewrites the files under ``STORE``
while the server runs, and signs with what the server machine holds (the online snapshot
and timestamp keys) plus whatever offline key a test says was stolen. Every refusal is a
:class:`SyncError` saying why, and leaves the vehicle's installed version as it was:
``DIR/current`` and every file under ``DIR/versions`` are compared byte for byte.

(Slow retrieval, a server that trickles, is in ``test_sync.py``.)
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections import Counter
from collections.abc import Iterator
from copy import deepcopy
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from securesystemslib.signer import Signer
from tuf.api.metadata import Metadata, MetaFile, Root, Snapshot, TargetFile, Targets, Timestamp
from tuf.api.serialization.json import JSONSerializer

from raccon.cli import main
from raccon.fleet import signing
from raccon.fleet.local import LocalServer
from raccon.fleet.service import Fleet
from raccon.fleet.tuf_repo import (
    RELEASE,
    FleetRepository,
    Lifetimes,
    TrustError,
    key_from_file,
)
from raccon.onboard.bundle import load_bundle
from raccon.vehicle.sync import RollbackError, SyncError, installed_version, sync
from tests.fleet.trust import Keys, init_trust, make_keys, publish, root_file, variant

#: python-tuf's cap on timestamp.json as the vehicle configures it (sync's _updater)
TIMESTAMP_CAP = 16384
#: how far past a cap a download may read before it is cut (httpx reads 64 KiB at a time)
READ_SLACK = 2 * 65536
#: the endless files the attacker serves
ENDLESS = 4 << 20


# ------------------------------------------------------------------ fixtures and helpers
@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Keys:
    """Three root and three targets keys (read only: shared by the module's tests)."""
    return make_keys(tmp_path_factory.mktemp("tuf-keys"))


@pytest.fixture(scope="module")
def bundle_v2(tiny_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return variant(tiny_bundle, tmp_path_factory.mktemp("bundle-v2") / "b", "2-threats")


@pytest.fixture(scope="module")
def bundle_evil(tiny_bundle: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return variant(tiny_bundle, tmp_path_factory.mktemp("bundle-evil") / "b", "666-evil")


@pytest.fixture
def fleet(tmp_path: Path, keys: Keys, tiny_bundle: Path) -> Iterator[Fleet]:
    """A store with its TUF repository (root and targets 2 of 3) and version 1 published,
    signed on the real clock (the server's, which renews the timestamp at half life)."""
    f = Fleet(None, tmp_path / "store")
    try:
        init_trust(f, keys)
        assert publish(f, tiny_bundle, keys) == 1
        yield f
    finally:
        f.close()


def _installed(models: Path) -> dict[str, str]:
    """What a vehicle runs: ``current`` and the SHA-256 of every file under ``versions``."""
    out = {"current": (models / "current").read_text() if (models / "current").exists()
           else ""}
    versions = models / "versions"
    if versions.is_dir():
        for p in sorted(versions.rglob("*")):
            if p.is_file():
                out[str(p.relative_to(models))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _refused(url: str, models: Path, match: str, error: type[SyncError] = SyncError,
             **kw: Any) -> SyncError:
    """Sync, expecting ``error`` with ``match``; the installed version must be untouched."""
    previous, before = installed_version(models), _installed(models)
    with pytest.raises(error, match=match) as info:
        sync(url, models, **kw)
    assert installed_version(models) == previous
    assert _installed(models) == before
    assert not list(models.glob(".staging-*"))
    return info.value


def _sync_v1(url: str, car: Path, store: Path) -> None:
    res = sync(url, car, trust_root=root_file(store))
    assert (res.status, res.version) == ("installed", 1)


def _meta(store: Path) -> Path:
    return store / "tuf" / "metadata"


def _version(source: Path | bytes) -> int:
    """The version of a metadata file (or of its bytes)."""
    data = source.read_bytes() if isinstance(source, Path) else source
    version: int = json.loads(data)["signed"]["version"]
    return version


def _write(path: Path, md: Metadata[Any]) -> bytes:
    data = md.to_bytes(JSONSerializer(compact=False))
    path.write_bytes(data)
    return data


def _signed(signed: Any, *signers: Signer) -> Metadata[Any]:
    md: Metadata[Any] = Metadata(signed)
    for s in signers:
        md.sign(s, append=True)
    return md


def _signer(path: Path) -> Signer:
    signer = key_from_file(path)[1]
    assert signer is not None
    return signer


def _online(store: Path, role: str) -> Signer:
    """The server's own online key of ``role`` (what an attacker on the server holds)."""
    return _signer(store / "tuf" / "keys" / f"{role}.key")


def _meta_file(data: bytes, version: int) -> MetaFile:
    return MetaFile(version=version, length=len(data),
                    hashes={"sha256": hashlib.sha256(data).hexdigest()})


def _in(hours: float) -> datetime:
    return (datetime.now(UTC) + timedelta(hours=hours)).replace(microsecond=0)


def _mirror(store: Path, www: Path) -> None:
    """Lay out in ``www`` what the fleet server serves, as a static mirror would: the
    metadata, and each target of the targets in force under its signed (hash-prefixed)
    name with the bytes the store holds for it now."""
    tuf = www / "v1" / "tuf"
    shutil.copytree(_meta(store), tuf / "metadata", dirs_exist_ok=True)
    for path, tf in FleetRepository(store).read("targets").signed.targets.items():
        folder, _, name = path.rpartition("/")
        sha = tf.hashes["sha256"]
        src = store / "tuf" / "targets" / f"{sha}.{RELEASE}" if path == RELEASE \
            else store / path
        dest = tuf / "targets" / folder / f"{sha}.{name}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dest)


class _Counted(httpx.SyncByteStream):
    def __init__(self, inner: httpx.SyncByteStream, counter: Counter[str], key: str) -> None:
        self.inner, self.counter, self.key = inner, counter, key

    def __iter__(self) -> Iterator[bytes]:
        for chunk in self.inner:
            self.counter[self.key] += len(chunk)
            yield chunk

    def close(self) -> None:
        self.inner.close()


class _CountingTransport(httpx.HTTPTransport):
    """Counts the body bytes the vehicle actually read, per URL path."""

    def __init__(self) -> None:
        super().__init__()
        self.read: Counter[str] = Counter()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        resp = super().handle_request(request)
        assert isinstance(resp.stream, httpx.SyncByteStream)
        return httpx.Response(resp.status_code, headers=resp.headers, request=request,
                              stream=_Counted(resp.stream, self.read, request.url.path),
                              extensions=resp.extensions)


# ------------------------------------------------------------------ 1. arbitrary software
def test_arbitrary_software_a_tampered_model_file_is_refused(
        fleet: Fleet, keys: Keys, bundle_v2: Path, tmp_path: Path,
        file_server: tuple[str, Path]) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    mirror_url, www = file_server
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        assert publish(fleet, bundle_v2, keys) == 2
        weights = fleet.store.model_dir(2) / "weights.npz"
        good = weights.read_bytes()
        bad = bytearray(good)
        bad[len(bad) // 2] ^= 0xFF
        weights.write_bytes(bytes(bad))
        # the fleet server itself checks a model file against the hash in its URL
        _refused(srv.url, car, r"models/2/[0-9a-f]{64}\.weights\.npz: HTTP 404")
        # a mirror the attacker runs serves the tampered bytes under the signed name
        _mirror(store, www)
        _refused(mirror_url, car, r"length or hash differs from the signed one \(tampered, "
                                  r"mixed or endless data\).*hash")
        # and a model file with bytes appended is cut at its signed length
        mirrored = next((www / "v1" / "tuf" / "targets" / "models" / "2").glob("*.weights.npz"))
        mirrored.write_bytes(good + b"\0" * ENDLESS)
        _refused(mirror_url, car, rf"longer than allowed \(endless data\): Downloaded \d+ "
                                  rf"bytes exceeding the maximum allowed length of {len(good)}")
        assert not (car / "versions" / "2").exists()
        weights.write_bytes(good)  # the store repaired: the same vehicle takes version 2
        res = sync(srv.url, car)
    assert (res.status, res.version, res.model_version) == ("installed", 2, "2-threats")


# ------------------------------------------------------------------ 2. rollback
def test_rollback_older_signed_metadata_or_an_older_release_is_refused(
        fleet: Fleet, keys: Keys, bundle_v2: Path, bundle_evil: Path, tiny_bundle: Path,
        tmp_path: Path) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    ts_path = _meta(store) / "timestamp.json"
    old_ts = ts_path.read_bytes()  # validly signed, not expired, from before version 2
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        assert publish(fleet, bundle_v2, keys) == 2
        assert sync(srv.url, car).version == 2
        new_ts = ts_path.read_bytes()
        ts_path.write_bytes(old_ts)  # the server replays the earlier timestamp
        _refused(srv.url, car, rf"older than the trusted or not the version .*names "
                               rf"\(a rollback or mix-and-match attack\): New timestamp "
                               rf"version {_version(ts_path)} must be >= {_version(new_ts)}")
        ts_path.write_bytes(new_ts)
        assert sync(srv.url, car).status == "up-to-date"

        # a release naming version 1, signed with the threshold (TUF's metadata is newer,
        # so only the vehicle's own check stands): refused as a rollback
        repo = fleet.repo()
        v1 = fleet.store.model_dir(1)
        prop = repo.propose_release(1, load_bundle(tiny_bundle).version,
                                    {p.name: p for p in v1.iterdir()}, "known-good",
                                    repo.signers(keys.targets[:2]), {})
        assert prop.complete
        message = "the fleet offers version 1, older than the installed version 2: " \
                  "refusing a rollback"
        _refused(srv.url, car, message, RollbackError)

        # version 2 signed again (threshold met) with other files: a number names one content
        other = fleet.store.model_dir(2)
        shutil.copyfile(bundle_evil / "bundle.json", other / "bundle.json")
        again = repo.propose_release(2, "666-evil", {p.name: p for p in other.iterdir()},
                                     "other", repo.signers(keys.targets[1:3]), {})
        assert again.complete
        _refused(srv.url, car, r"the fleet offers version 2 with other files than the "
                               r"installed version 2 \(bundle\.json\): refusing it")

        # a vehicle whose TUF directory was lost (it trusts root v1 again) is served the
        # whole metadata of before version 2, still valid: TUF cannot tell, the vehicle can
        shutil.rmtree(car / "tuf")
        ts_path.write_bytes(old_ts)
        _refused(srv.url, car, message, RollbackError, trust_root=root_file(store))
    assert (car / "versions" / "2" / "bundle.json").is_file()


# ------------------------------------------------------------------ 3. indefinite freeze
def test_freeze_a_vehicle_refuses_an_expired_timestamp_which_the_server_renews_at_half_life(
        fleet: Fleet, tmp_path: Path) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    ts_path = _meta(store) / "timestamp.json"
    signed = Metadata[Timestamp].from_bytes(ts_path.read_bytes()).signed
    life = timedelta(hours=6)  # the default lifetime
    late = signed.expires + timedelta(minutes=30)  # the vehicle's clock past the expiry
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        _refused(srv.url, car, r"refusing expired metadata .*\(a freeze attack or a stale "
                               r"server\): timestamp\.json is expired", now=lambda: late)

        # the server's clock 40% into the timestamp's life: nothing to renew yet
        before = ts_path.read_bytes()
        assert not fleet.repo(now=signed.expires - life * 0.6).refresh_online()
        assert ts_path.read_bytes() == before
        # past half its life: signed again, for a full lifetime from then
        half = signed.expires - life * 0.4
        n_snapshots = len(list(_meta(store).glob("*.snapshot.json")))
        assert fleet.repo(now=half).refresh_online()
        renewed = Metadata[Timestamp].from_bytes(ts_path.read_bytes()).signed
        assert renewed.version == signed.version + 1
        assert renewed.expires == half + life
        assert renewed.snapshot_meta == signed.snapshot_meta  # the snapshot had time left
        assert len(list(_meta(store).glob("*.snapshot.json"))) == n_snapshots
        res = sync(srv.url, car, now=lambda: late)
    assert (res.status, res.version) == ("up-to-date", 1)


@pytest.mark.parametrize("hours_ago", [7, 30])
def test_freeze_a_mirror_replaying_a_stale_timestamp_is_refused_and_the_server_renews_it(
        tmp_path: Path, keys: Keys, tiny_bundle: Path, bundle_v2: Path,
        file_server: tuple[str, Path], hours_ago: int) -> None:
    """Everything signed hours ago (the timestamp lives 6, the snapshot 24): a server that
    was down that long signs again at the first request; a mirror frozen then cannot."""
    store, car = tmp_path / "store", tmp_path / "car"
    mirror_url, www = file_server
    past = datetime.now(UTC) - timedelta(hours=hours_ago)
    fleet = Fleet(None, store)
    try:
        init_trust(fleet, keys, now=past)
        assert publish(fleet, tiny_bundle, keys, now=past) == 1
        ts_path = _meta(store) / "timestamp.json"
        stale = Metadata[Timestamp].from_bytes(ts_path.read_bytes()).signed
        assert stale.is_expired(datetime.now(UTC))
        with LocalServer(store) as srv:
            _sync_v1(srv.url, car, store)
            fresh = Metadata[Timestamp].from_bytes(ts_path.read_bytes()).signed
            assert fresh.version == stale.version + 1
            assert not fresh.is_expired(datetime.now(UTC) + timedelta(hours=5))
            snapshot = FleetRepository(store).read("snapshot").signed
            assert fresh.snapshot_meta.version == snapshot.version
            assert not snapshot.is_expired(datetime.now(UTC) + timedelta(hours=5))

            assert publish(fleet, bundle_v2, keys, now=past) == 2  # signed then too
            _mirror(store, www)
            _refused(mirror_url, car, r"\(a freeze attack or a stale server\): timestamp\.json "
                                      r"is expired")
            res = sync(srv.url, car)  # the server signs the timestamp again: accepted
    finally:
        fleet.close()
    assert (res.status, res.version) == ("installed", 2)


# ------------------------------------------------------------------ 4. endless data
def test_endless_data_an_oversized_timestamp_or_release_is_cut_off(
        fleet: Fleet, keys: Keys, bundle_v2: Path, tmp_path: Path) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    ts_path = _meta(store) / "timestamp.json"
    transport = _CountingTransport()
    with LocalServer(store) as srv, httpx.Client(transport=transport, timeout=30) as client:
        _sync_v1(srv.url, car, store)
        # the server (it has the timestamp key) signs a 4 MiB timestamp: valid JSON, valid
        # signature, the padding in a field python-tuf keeps as unrecognized
        honest = ts_path.read_bytes()
        md = Metadata[Timestamp].from_bytes(honest)
        md.signed.version += 1
        md.signed.unrecognized_fields["padding"] = "0" * ENDLESS
        md.sign(_online(store, "timestamp"))
        assert len(_write(ts_path, md)) > ENDLESS
        _refused(srv.url, car, rf"longer than allowed \(endless data\): Downloaded \d+ bytes "
                               rf"exceeding the maximum allowed length of {TIMESTAMP_CAP}",
                 client=client)
        assert 0 < transport.read["/v1/tuf/metadata/timestamp.json"] \
            <= TIMESTAMP_CAP + READ_SLACK
        ts_path.write_bytes(honest)

        # version 2's release pointer with 4 MiB of JSON whitespace appended
        assert publish(fleet, bundle_v2, keys) == 2
        info = FleetRepository(store).read("targets").signed.targets[RELEASE]
        sha = info.hashes["sha256"]
        pointer = store / "tuf" / "targets" / f"{sha}.{RELEASE}"
        with pointer.open("ab") as f:
            f.write(b" " * ENDLESS)
        _refused(srv.url, car, rf"longer than allowed \(endless data\): Downloaded \d+ bytes "
                               rf"exceeding the maximum allowed length of {info.length}",
                 client=client)
        assert 0 < transport.read[f"/v1/tuf/targets/{sha}.{RELEASE}"] \
            <= info.length + READ_SLACK
        with pointer.open("r+b") as f:
            f.truncate(info.length)

        # the snapshot gives no length for targets: a new targets version (a renewal) served
        # with 4 MiB of whitespace after it is cut at the vehicle's metadata cap
        assert fleet.renew(keys.targets[:2]).complete
        targets = _meta(store) / f"{FleetRepository(store).latest_version('targets')}" \
                                 ".targets.json"
        with targets.open("ab") as f:
            f.write(b" " * ENDLESS)
        cap = 1 << 20  # sync's default max_metadata_bytes
        _refused(srv.url, car, rf"longer than allowed \(endless data\): Downloaded \d+ bytes "
                               rf"exceeding the maximum allowed length of {cap}",
                 client=client)
        assert 0 < transport.read[f"/v1/tuf/metadata/{targets.name}"] <= cap + READ_SLACK
    assert not (car / "versions" / "2").exists()


# ------------------------------------------------------------------ 5. mix-and-match
def test_mix_and_match_targets_of_another_version_are_refused(
        fleet: Fleet, keys: Keys, bundle_v2: Path, tmp_path: Path) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    meta = _meta(store)
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        old_t = FleetRepository(store).latest_version("targets")
        assert old_t is not None
        assert publish(fleet, bundle_v2, keys) == 2
        new_t = old_t + 1
        # the file named for the new targets version holds the old one (validly signed)
        (meta / f"{new_t}.targets.json").write_bytes((meta / f"{old_t}.targets.json")
                                                     .read_bytes())
        _refused(srv.url, car, rf"Expected targets v{new_t}, got v{old_t}\.")

        # with the online keys: a new snapshot naming the old targets version, and a
        # timestamp for it; the vehicle has seen a snapshot naming the new one
        snap = FleetRepository(store).latest_version("snapshot")
        assert snap is not None
        data = _write(meta / f"{snap + 1}.snapshot.json", _signed(
            Snapshot(version=snap + 1, expires=_in(24),
                     meta={"targets.json": MetaFile(version=old_t)}),
            _online(store, "snapshot")))
        ts = _version(meta / "timestamp.json")
        _write(meta / "timestamp.json", _signed(
            Timestamp(version=ts + 1, expires=_in(6),
                      snapshot_meta=_meta_file(data, snap + 1)), _online(store, "timestamp")))
        _refused(srv.url, car, r"older than the trusted or not the version .*names "
                               r"\(a rollback or mix-and-match attack\): Expected "
                               r"targets\.json version")
    assert installed_version(car) == 1


# ------------------------------------------------------------------ 6. one targets key
def test_one_targets_key_proposes_and_a_second_approves_but_one_alone_cannot_publish(
        fleet: Fleet, keys: Keys, bundle_v2: Path, bundle_evil: Path, tmp_path: Path) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        prop = fleet.publish(bundle_v2, keys.targets[:1])
        assert not prop.complete and (len(prop.signed_by), prop.threshold) == (1, 2)
        res = sync(srv.url, car)  # a proposal is not published: vehicles do not see it
        assert (res.status, res.version) == ("up-to-date", 1)
        latest = fleet.db.latest_version()
        assert latest is not None and latest["version"] == 1
        assert fleet.approve(keys.targets[1:2]).complete
        res = sync(srv.url, car)
        assert (res.status, res.version, res.model_version) == ("installed", 2, "2-threats")

        # the attacker holds one targets key (the third) and the server with its online
        # keys: a release of its own, signed by that key, and a valid snapshot and timestamp
        repo = fleet.repo()
        evil = fleet.store.model_dir(3)
        shutil.copytree(bundle_evil, evil)
        release = signing.canonical_json({"version": 3, "model_version": "666-evil",
                                          "files": sorted(p.name for p in evil.iterdir()),
                                          "source": "evil"})
        (repo.targets_dir / f"{hashlib.sha256(release).hexdigest()}.{RELEASE}") \
            .write_bytes(release)
        t = repo.latest_version("targets")
        assert t is not None
        forged = Targets(version=t + 1, expires=_in(24 * 90))
        forged.targets[RELEASE] = TargetFile.from_data(RELEASE, release)
        for p in sorted(evil.iterdir()):
            tf = TargetFile.from_file(f"models/3/{p.name}", str(p))
            forged.targets[tf.path] = tf
        _write(repo.meta_dir / f"{t + 1}.targets.json", _signed(forged,
                                                                _signer(keys.targets[2])))
        # the server's own snapshot key never vouches for targets below the threshold ...
        assert not repo.do_snapshot()[0]
        # ... so the attacker signs snapshot and timestamp with the online keys it found
        snap = repo.latest_version("snapshot")
        assert snap is not None
        data = _write(repo.meta_dir / f"{snap + 1}.snapshot.json", _signed(
            Snapshot(version=snap + 1, expires=_in(24),
                     meta={"targets.json": MetaFile(version=t + 1)}),
            _online(fleet.store.root, "snapshot")))
        _write(repo.meta_dir / "timestamp.json", _signed(
            Timestamp(version=_version(repo.meta_dir / "timestamp.json") + 1, expires=_in(6),
                      snapshot_meta=_meta_file(data, snap + 1)),
            _online(fleet.store.root, "timestamp")))
        _refused(srv.url, car, r"without the threshold of valid signatures: targets was "
                               r"signed by 1/2 keys")
    assert not (car / "versions" / "3").exists()


# ------------------------------------------------------------------ 7. the timestamp key
def test_a_stolen_timestamp_key_cannot_change_the_snapshot_or_the_targets(
        fleet: Fleet, bundle_evil: Path, tmp_path: Path) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    meta, ts_key = _meta(store), _online(store, "timestamp")
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        trusted_targets = (car / "tuf" / "targets.json").read_bytes()
        repo = FleetRepository(store)
        t, snap = repo.latest_version("targets"), repo.latest_version("snapshot")
        assert t is not None and snap is not None
        ts = _version(meta / "timestamp.json")
        # targets and a snapshot of the attacker's, both signed by the timestamp key
        forged = Targets(version=t + 1, expires=_in(24))
        for p in sorted(bundle_evil.iterdir()):
            forged.targets[f"models/2/{p.name}"] = TargetFile.from_file(f"models/2/{p.name}",
                                                                        str(p))
        _write(meta / f"{t + 1}.targets.json", _signed(forged, ts_key))
        data = _write(meta / f"{snap + 1}.snapshot.json", _signed(
            Snapshot(version=snap + 1, expires=_in(24),
                     meta={"targets.json": MetaFile(version=t + 1)}), ts_key))
        _write(meta / "timestamp.json", _signed(
            Timestamp(version=ts + 1, expires=_in(6), snapshot_meta=_meta_file(data, snap + 1)),
            ts_key))
        _refused(srv.url, car, r"without the threshold of valid signatures: snapshot was "
                               r"signed by 0/1 keys")
        # a timestamp naming a snapshot version that does not exist
        _write(meta / "timestamp.json", _signed(
            Timestamp(version=ts + 2, expires=_in(6), snapshot_meta=MetaFile(version=99)),
            ts_key))
        _refused(srv.url, car, r"/v1/tuf/metadata/99\.snapshot\.json: HTTP 404")
    assert (car / "tuf" / "targets.json").read_bytes() == trusted_targets
    assert trusted_targets == (meta / f"{t}.targets.json").read_bytes()


# ------------------------------------------------------------------ 8. root rotation
def _key_args(option: str, paths: list[Path]) -> list[str]:
    return [a for p in paths for a in (option, str(p))]


def test_root_rotation_is_followed_and_a_root_signed_by_one_old_key_is_refused(
        fleet: Fleet, keys: Keys, bundle_v2: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    new = make_keys(tmp_path / "new-keys", n_targets=0, prefix="new-")
    old_online = {r: _online(store, r).public_key.keyid for r in ("snapshot", "timestamp")}
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        capsys.readouterr()
        assert main(["fleet", "rotate-root", "--store", str(store),
                     *_key_args("--sign-key", keys.root[:2] + new.root[:2]),
                     *_key_args("--root-key", [Keys.pub(k) for k in new.root]),
                     "--rotate-online"]) == 0
        assert "root v2 written" in capsys.readouterr().out
        root2 = Metadata[Root].from_file(str(root_file(store, 2))).signed
        assert set(root2.roles["root"].keyids) == {key_from_file(Keys.pub(k))[0].keyid
                                                   for k in new.root}
        for role, keyid in old_online.items():
            assert root2.roles[role].keyids == [_online(store, role).public_key.keyid]
            assert keyid not in root2.roles[role].keyids

        res = sync(srv.url, car)  # no trust root given: the one it trusts, root v1
        assert (res.status, res.version) == ("up-to-date", 1)
        assert _version(car / "tuf" / "root.json") == 2
        assert publish(fleet, bundle_v2, keys) == 2  # under root v2 and its online keys
        res = sync(srv.url, car)
        assert (res.status, res.version) == ("installed", 2)

        # one stolen key of root v2 (threshold 2) signs a root v3 naming the thief's keys
        thief = make_keys(tmp_path / "thief", n_targets=0, prefix="thief-")
        root3 = deepcopy(root2)
        root3.version = 3
        for keyid in list(root3.roles["root"].keyids):
            root3.revoke_key(keyid, "root")
        for k in thief.root:
            root3.add_key(key_from_file(Keys.pub(k))[0], "root")
        _write(root_file(store, 3), _signed(root3, _signer(new.root[0]),
                                            *(_signer(k) for k in thief.root)))
        _refused(srv.url, car, r"without the threshold of valid signatures: root was signed "
                               r"by 1/2 keys")
    assert _version(car / "tuf" / "root.json") == 2


@pytest.mark.parametrize(("n_old", "n_new", "whose"), [(1, 2, "old"), (2, 1, "new")])
def test_rotate_root_without_a_threshold_of_old_and_new_keys_writes_nothing(
        fleet: Fleet, keys: Keys, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        n_old: int, n_new: int, whose: str) -> None:
    store = fleet.store.root
    new = make_keys(tmp_path / "new-keys", n_targets=0, prefix="new-")

    def tree() -> dict[str, bytes]:
        return {str(p.relative_to(store)): p.read_bytes()
                for p in sorted((store / "tuf").rglob("*")) if p.is_file()}

    before = tree()
    capsys.readouterr()
    assert main(["fleet", "rotate-root", "--store", str(store),
                 *_key_args("--sign-key", keys.root[:n_old] + new.root[:n_new]),
                 *_key_args("--root-key", [Keys.pub(k) for k in new.root]),
                 "--rotate-online"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert f"root v2 has 1 signatures by the {whose} root's keys and needs 2" in err
    assert tree() == before  # no root v2, no new online keys left behind


# ------------------------------------------------------------------ 9. migration
def _legacy_store(store: Path, bundle: Path, legacy_key: Path) -> tuple[Fleet, Path]:
    """A store of the format before TUF: version 1 in ``models/1`` with its single-key
    ``metadata.json``, and its row in the database. Returns the fleet and ``models/1``."""
    fleet = Fleet(None, store)
    d = fleet.store.model_dir(1)
    shutil.copytree(bundle, d)
    created = datetime.now(UTC).replace(microsecond=0) - timedelta(days=30)
    expires = created + timedelta(days=90)
    model_version = load_bundle(d).version
    signed = {"_type": "raccon.targets/1", "version": 1, "created": signing.utc_iso(created),
              "expires": signing.utc_iso(expires), "model_version": model_version,
              "files": {p.name: signing.file_info(p) for p in sorted(d.iterdir())},
              "source": "m"}
    doc = signing.sign_metadata(signed, signing.load_private_key(legacy_key))
    (d / "metadata.json").write_text(json.dumps(doc))
    fleet.db.add_version(1, model_version, created, expires, "m", "{}")
    return fleet, d


def _legacy_vehicle(models: Path, published: Path) -> Path:
    """A vehicle of the format before TUF with version 1 installed (no ``tuf``)."""
    shutil.copytree(published, models / "versions" / "1")
    (models / "current").write_text("1\n")
    return models


def test_migration_from_the_single_key_format(
        tmp_path: Path, keys: Keys, tiny_bundle: Path, bundle_v2: Path) -> None:
    store = tmp_path / "store"
    legacy_key, legacy_pub = signing.generate_keypair(tmp_path / "legacy")
    fleet, v1 = _legacy_store(store, tiny_bundle, legacy_key)
    try:
        init_trust(fleet, keys, legacy_key=legacy_key)
        repo = fleet.repo()
        targets = repo.read("targets", 1).signed.targets
        assert set(targets) == {RELEASE, "models/1/bundle.json", "models/1/weights.npz"}
        sha = targets[RELEASE].hashes["sha256"]
        release = json.loads((repo.targets_dir / f"{sha}.{RELEASE}").read_bytes())
        assert release == {"version": 1, "model_version": load_bundle(tiny_bundle).version,
                           "files": ["bundle.json", "weights.npz"], "source": "m"}

        car = _legacy_vehicle(tmp_path / "car", v1)
        other = _legacy_vehicle(tmp_path / "other", v1)
        bare = _legacy_vehicle(tmp_path / "bare", v1)
        with LocalServer(store) as srv:
            gone = httpx.get(f"{srv.url}/v1/models/latest", timeout=10)
            assert gone.status_code == 410
            assert "raccon vehicle sync" in gone.json()["detail"]

            res = sync(srv.url, car, trust_key=legacy_pub)  # the handover gives root v1
            assert (res.status, res.version) == ("up-to-date", 1)
            assert (car / "tuf" / "root.json").read_bytes() == root_file(store).read_bytes()
            assert publish(fleet, bundle_v2, keys) == 2
            res = sync(srv.url, car)  # from now on the root it trusts
            assert (res.status, res.version, res.model_version) == ("installed", 2,
                                                                    "2-threats")

            _refused(srv.url, bare, r"no trust anchor: give the fleet's root\.json")
            # the server's handover re-signed by a key that is not the fleet's earlier one
            handover = repo.dir / "handover.json"
            doc = json.loads(handover.read_bytes())
            thief_key, _ = signing.generate_keypair(tmp_path / "thief")
            handover.write_text(json.dumps(signing.sign_metadata(
                doc["signed"], signing.load_private_key(thief_key))))
            _refused(srv.url, other, "the handover is not signed by the trusted key",
                     trust_key=legacy_pub)
    finally:
        fleet.close()
    assert not (other / "tuf" / "root.json").exists()


# ------------------------------------------------------------------ 10. the CLI's clock
def test_the_vehicle_cli_checks_expiry_against_its_now_option(
        fleet: Fleet, keys: Keys, bundle_v2: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    store, car = fleet.store.root, tmp_path / "car"
    with LocalServer(store) as srv:
        args = ["vehicle", "sync", "--server", srv.url, "--models", str(car)]
        assert main([*args, "--trust-root", str(root_file(store))]) == 0
        assert publish(fleet, bundle_v2, keys) == 2
        before = _installed(car)
        capsys.readouterr()
        assert main([*args, "--now", "2099-01-01T00:00:00Z"]) == 2
        err = " ".join(capsys.readouterr().err.split())
        assert "refusing expired metadata" in err and "keeping the installed version" in err
        assert main([*args, "--now", "2026-12-24T12:00:00"]) == 2
        err = " ".join(capsys.readouterr().err.split())
        assert "--now: got '2026-12-24T12:00:00'; give the time zone (Z for UTC)" in err
        assert (installed_version(car), _installed(car)) == (1, before)
        now = datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        assert main([*args, "--now", now]) == 0
    assert installed_version(car) == 2


# ------------------------------------------------------------------ the freeze window
@pytest.mark.parametrize("server_first", [False, True])
def test_the_server_renews_the_timestamp_for_the_lifetime_chosen_at_trust_init(
        tmp_path: Path, keys: Keys, tiny_bundle: Path, server_first: bool) -> None:
    """trust-init asks for 1-hour timestamps, and they were signed 45 minutes ago (past half
    their life): the server signs the timestamp again for 1 hour, not its default 6, whether
    it was started after trust-init or before (a fleet that served uploads first, as when it
    migrates from the earlier format). (Before: the server read ``lifetimes.json`` once, at
    start, and a server started first signed 6-hour timestamps.)"""
    store, car = tmp_path / "store", tmp_path / "car"
    past = datetime.now(UTC) - timedelta(minutes=45)
    fleet, srv = Fleet(None, store), LocalServer(store)
    try:
        if server_first:
            srv.start()
        prop = fleet.init_trust(keys.root[:2] + [Keys.pub(keys.root[2])], 2,
                                keys.targets[:2] + [Keys.pub(keys.targets[2])], 2, now=past,
                                lifetimes=Lifetimes(timestamp=timedelta(hours=1)))
        assert prop.complete
        assert publish(fleet, tiny_bundle, keys, now=past) == 1
        if not server_first:
            srv.start()
        _sync_v1(srv.url, car, store)
        served = Metadata[Timestamp].from_bytes(
            (_meta(store) / "timestamp.json").read_bytes()).signed
    finally:
        srv.stop()
        fleet.close()
    assert _in(0.75) < served.expires <= _in(1)  # renewed, for 1 hour


# ------------------------------------------------------------------ a publish that fails
def test_a_publish_that_fails_to_sign_the_timestamp_leaves_vehicles_on_the_version_in_force(
        fleet: Fleet, keys: Keys, bundle_v2: Path, tmp_path: Path) -> None:
    """A publish refused because the timestamp cannot be signed leaves nothing in force that
    a later renewal would publish. (Before: targets N and the snapshot naming it stayed, the
    version's files were deleted, and the next timestamp renewal made every sync fail.)"""
    store, car = fleet.store.root, tmp_path / "car"
    ts_key = store / "tuf" / "keys" / "timestamp.key"
    with LocalServer(store) as srv:
        _sync_v1(srv.url, car, store)
        before = sorted(p.name for p in _meta(store).iterdir())
        aside = ts_key.rename(ts_key.with_name("aside.key"))  # e.g. a disk being swapped
        with pytest.raises(TrustError, match=r"the timestamp key .* is missing"):
            fleet.publish(bundle_v2, keys.targets[:2])
        aside.rename(ts_key)
        assert sorted(p.name for p in _meta(store).iterdir()) == before
        latest = fleet.db.latest_version()
        assert latest is not None and latest["version"] == 1  # version 2 was not published
        assert sync(srv.url, car).status == "up-to-date"
        # the server renews the timestamp past half its life (here on a clock 4 hours on)
        later = datetime.now(UTC) + timedelta(hours=4)
        assert fleet.repo(now=later).refresh_online()
        res = sync(srv.url, car, now=lambda: later)
    assert (res.status, res.version) == ("up-to-date", 1)
