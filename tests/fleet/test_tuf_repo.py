"""The fleet's TUF repository on its own: proposals judged by their signed content, offline
signing, publishing that never half-happens, online keys that survive an interrupted rotation,
lifetimes, and the refusals of trust-init."""

from __future__ import annotations

import json
import shutil
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from raccon.cli import main
from raccon.fleet.service import Fleet
from raccon.fleet.tuf_repo import FleetRepository, Lifetimes, TrustError
from tests.fleet.trust import Keys, init_trust, make_keys, publish, variant


def test_approval_reads_the_signed_release_not_the_proposal_files_notes(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tmp_path: Path) -> None:
    """The machine holding the store rewrites the proposal's notes to look benign: what is
    shown, recorded and published is what the targets sign."""
    prop = fleet.publish(variant(tiny_bundle, tmp_path / "evil", "666-evil"),
                         keys.targets[:1])
    path = fleet.store.root / "tuf" / "proposal.json"
    doc = json.loads(path.read_text())
    doc["record"]["model_version"] = "1-benign"
    doc["release"] = {"version": 1, "model_version": "1-benign"}  # a field nobody reads
    path.write_text(json.dumps(doc))
    waiting = fleet.repo().pending()
    assert waiting is not None and waiting.release is not None
    assert waiting.release["model_version"] == "666-evil" and "666-evil" in waiting.describe()
    done = fleet.approve(keys.targets[1:2])
    assert done.complete and prop.release == done.release
    latest = fleet.db.latest_version()
    assert latest is not None and latest["model_version"] == "666-evil"
    # a release file changed on disk after signing is refused, not shown
    [pointer] = (fleet.store.root / "tuf" / "targets").glob("*.release.json")
    fleet.publish(tiny_bundle, keys.targets[:1])
    for p in (fleet.store.root / "tuf" / "targets").glob("*.release.json"):
        if p != pointer:
            p.write_bytes(p.read_bytes().replace(b'"version":2', b'"version":9'))
    with pytest.raises(TrustError, match="not the one signed"):
        fleet.approve(keys.targets[1:2])


def test_a_proposal_is_signed_offline_and_approved_from_the_file(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    fleet.publish(tiny_bundle, keys.targets[:1])
    carried = tmp_path / "usb" / "proposal.json"  # to the offline machine and back
    carried.parent.mkdir()
    shutil.copyfile(fleet.store.root / "tuf" / "proposal.json", carried)
    assert main(["fleet", "sign-proposal", str(carried), "--key", str(keys.targets[2]),
                 "--yes"]) == 0
    assert "2 signature(s)" in capsys.readouterr().out
    other = tmp_path / "other.json"  # signatures over another proposal do not count
    doc = json.loads(carried.read_text())
    doc["targets"]["signed"]["version"] += 1
    other.write_text(json.dumps(doc))
    with pytest.raises(TrustError, match="another proposal"):
        fleet.approve([], signed_file=other)
    assert fleet.db.list_versions() == []
    store = str(fleet.store.root)
    capsys.readouterr()
    assert main(["fleet", "approve", "--yes", "--store", store]) == 2  # one of 2 signatures
    assert "give --key" in capsys.readouterr().err
    assert main(["fleet", "approve", "--signed", str(carried), "--yes", "--store", store]) == 0
    assert [v["version"] for v in fleet.db.list_versions()] == [1]
    assert main(["fleet", "approve", "--yes", "--store", store]) == 2
    assert "nothing is waiting" in capsys.readouterr().err


def test_a_publish_that_cannot_sign_the_timestamp_publishes_nothing(
        fleet: Fleet, keys: Keys, tiny_bundle: Path) -> None:
    publish(fleet, tiny_bundle, keys)
    repo = fleet.repo()
    before = sorted(p.name for p in repo.meta_dir.iterdir())
    timestamp = repo.keys_dir / "timestamp.key"
    hidden = timestamp.with_name("elsewhere")
    timestamp.rename(hidden)
    with pytest.raises(TrustError, match="timestamp key .* is missing"):
        fleet.publish(tiny_bundle, keys.targets[:2])
    assert sorted(p.name for p in repo.meta_dir.iterdir()) == before
    assert repo.pending() is not None  # kept: approve it once the key is back
    hidden.rename(timestamp)
    done = fleet.approve([])  # it has its signatures
    assert done.complete and done.release is not None and done.release["version"] == 2
    assert [v["version"] for v in fleet.db.list_versions()] == [1, 2]
    assert publish(fleet, tiny_bundle, keys) == 3


def test_numbers_follow_the_release_in_force_when_the_table_lags(
        fleet: Fleet, keys: Keys, tiny_bundle: Path) -> None:
    """A crash between publishing and recording leaves the table behind the targets: the
    next release takes the next number anyway."""
    publish(fleet, tiny_bundle, keys)
    with fleet.db.engine.begin() as conn:
        conn.exec_driver_sql("DELETE FROM versions")
    assert publish(fleet, tiny_bundle, keys) == 2
    assert fleet.repo().release_in_force()["version"] == 2  # type: ignore[index]


def test_a_publish_interrupted_before_the_timestamp_is_rolled_back_not_published_later(
        fleet: Fleet, keys: Keys, tiny_bundle: Path) -> None:
    """A power loss after targets and snapshot were written, before the timestamp: the next
    writer (here the server's refresh) removes them, so they never go live unrecorded, and
    the proposal, still there, publishes them properly."""
    publish(fleet, tiny_bundle, keys)
    repo = fleet.repo()
    before = sorted(p.name for p in repo.meta_dir.iterdir())
    real = repo.do_timestamp
    repo.do_timestamp = lambda force=False: (_ for _ in ()).throw(SystemExit("power loss"))  # type: ignore[method-assign, assignment]
    try:
        with pytest.raises(SystemExit):
            fleet.publish(tiny_bundle, keys.targets[:2])
    finally:
        repo.do_timestamp = real  # type: ignore[method-assign]
    assert sorted(p.name for p in repo.meta_dir.iterdir()) == before  # rolled back at once
    # the same state as a crash leaves it: written, then the process gone
    prop = repo.pending()
    assert prop is not None and prop.complete
    repo._write("targets", prop.metadata)
    repo.do_snapshot()
    assert sorted(p.name for p in repo.meta_dir.iterdir()) != before
    server = FleetRepository(fleet.store.root)
    server.refresh_online()
    with server.locked():
        pass
    assert sorted(p.name for p in repo.meta_dir.iterdir()) == before
    assert fleet.approve([]).complete
    assert [v["version"] for v in fleet.db.list_versions()] == [1, 2]


def test_unsigned_targets_on_disk_are_never_signed_again(
        fleet: Fleet, keys: Keys, tiny_bundle: Path) -> None:
    """Someone on the server writes a targets version of their own, with a snapshot and a
    timestamp naming it (the online keys are there): a renewal refuses to sign it, and it
    is not taken as the release in force. (Without them it is removed as a half-publish.)"""
    publish(fleet, tiny_bundle, keys)
    repo = fleet.repo()
    md = repo.read("targets")
    md.signed.version += 1
    md.signatures.clear()
    (repo.meta_dir / f"{md.signed.version}.targets.json").write_bytes(md.to_bytes())
    repo.do_snapshot()  # the server's own snapshot key does not vouch for them
    assert repo.read("snapshot").signed.meta["targets.json"].version == md.signed.version - 1
    snap = repo.read("snapshot")  # the attacker signs one with the key it found there
    snap.signed.version += 1
    snap.signed.meta["targets.json"].version = md.signed.version
    snap.sign(repo.online_signer("snapshot"))
    (repo.meta_dir / f"{snap.signed.version}.snapshot.json").write_bytes(snap.to_bytes())
    ts = repo.read("timestamp")
    ts.signed.version += 1
    ts.signed.snapshot_meta = repo.snapshot_info
    ts.sign(repo.online_signer("timestamp"))
    (repo.meta_dir / "timestamp.json").write_bytes(ts.to_bytes())
    with pytest.raises(TrustError, match="has 0 valid signatures and needs 2"):
        fleet.renew(keys.targets[:2])
    with pytest.raises(TrustError, match="not the targets the fleet signed"):
        repo.release_in_force()


def test_offline_signatures_count_only_when_valid_and_by_targets_keys(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tmp_path: Path) -> None:
    fleet.publish(tiny_bundle, keys.targets[:1])
    repo = fleet.repo()
    carried = tmp_path / "p.json"
    shutil.copyfile(repo.dir / "proposal.json", carried)
    from raccon.fleet.tuf_repo import sign_proposal_file

    sign_proposal_file(carried, [keys.root[0]])  # a key that is no targets key
    with pytest.raises(TrustError, match="adds no valid signature"):
        fleet.approve([], signed_file=carried)
    sign_proposal_file(carried, [keys.targets[1]])
    doc = json.loads(carried.read_text())
    for sig in doc["targets"]["signatures"]:  # the retraining key's signature, garbled
        if sig["keyid"] == repo.pending().signed_by[0]:  # type: ignore[union-attr]
            sig["sig"] = "00" * 64
    carried.write_text(json.dumps(doc))
    done = fleet.approve([], signed_file=carried)
    assert done.complete and len(done.metadata.signatures) == 2  # the root key's left out
    assert [v["version"] for v in fleet.db.list_versions()] == [1]


def test_approval_of_a_proposal_other_than_the_one_shown_is_refused(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tmp_path: Path) -> None:
    shown = fleet.publish(tiny_bundle, keys.targets[:1]).digest
    fleet.withdraw()
    fleet.publish(variant(tiny_bundle, tmp_path / "other", "2-other"), keys.targets[:1])
    with pytest.raises(TrustError, match="not the one shown"):
        fleet.approve(keys.targets[1:2], expect=shown)
    assert fleet.db.list_versions() == []


def test_online_keys_survive_a_rotation_interrupted_after_the_root(
        fleet: Fleet, keys: Keys, tiny_bundle: Path) -> None:
    """A crash after the new root was written, with the snapshot key renamed and the
    timestamp key not: a server started after it takes both over and signs snapshot and
    timestamp again at once (the ones on disk are by retired keys)."""
    publish(fleet, tiny_bundle, keys)
    repo = fleet.repo()
    activate = repo._activate_online_keys

    def half(roles: object = None) -> None:
        activate(("snapshot",))
        raise OSError("power loss")

    repo._activate_online_keys = half  # type: ignore[method-assign, assignment]
    with pytest.raises(OSError, match="power loss"):
        repo.rotate_root(keys.root[:2], rotate_online=True)
    repo._activate_online_keys = activate  # type: ignore[method-assign]
    assert (repo.keys_dir / "next-timestamp.key").is_file()
    assert not (repo.keys_dir / "next-snapshot.key").exists()
    server = FleetRepository(fleet.store.root)
    assert server.refresh_online()  # not due by time: due because no key in force signed it
    root = server.root_md().signed
    for role in ("snapshot", "timestamp"):
        md = server.read(role)
        root.verify_delegate(role, md.signed_bytes, md.signatures)
    assert not list(repo.keys_dir.glob("next-*"))
    assert len(list(repo.keys_dir.glob("retired-*-timestamp.key"))) == 1
    assert publish(fleet, tiny_bundle, keys) == 2


def test_the_server_signs_with_the_lifetimes_chosen_at_trust_init(tmp_path: Path,
                                                                  keys: Keys) -> None:
    t0 = datetime(2030, 1, 1, tzinfo=UTC)
    clock = [t0]
    early = FleetRepository(tmp_path / "store", now=lambda: clock[0])  # before trust-init
    fleet = Fleet(None, tmp_path / "store")
    try:
        fleet.init_trust(keys.root[:2], 2, keys.targets[:2], 2, now=t0,
                         lifetimes=Lifetimes(timestamp=timedelta(hours=1)))
    finally:
        fleet.close()
    assert early.lifetimes.timestamp == timedelta(hours=1)
    assert not early.refresh_online()  # fresh
    clock[0] = t0 + timedelta(minutes=31)  # past half of the hour
    assert early.refresh_online()
    assert early.read("timestamp").signed.expires == clock[0] + timedelta(hours=1)
    assert early.read("timestamp").signed.version == 2


def test_trust_init_refuses_twice_and_a_changed_legacy_store_offers_a_way_on(
        tmp_path: Path, keys: Keys, tiny_bundle: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    fleet = Fleet(None, tmp_path / "store")
    try:
        init_trust(fleet, keys)
        with pytest.raises(TrustError, match="already holds a root"):
            init_trust(fleet, keys)
    finally:
        fleet.close()
    legacy = Fleet(None, tmp_path / "legacy")  # a version of the earlier format, changed
    try:
        d = legacy.store.model_dir(1)
        shutil.copytree(tiny_bundle, d)
        (d / "metadata.json").write_text(json.dumps({"signed": {"files": {
            "bundle.json": {"length": 1, "sha256": "0" * 64}}}}))
        legacy.db.add_version(1, "1-old", datetime.now(UTC), datetime.now(UTC), "x", "{}")
        with pytest.raises(TrustError, match="differs from its signed metadata .*"
                                             "--no-carry-over"):
            init_trust(legacy, keys)
        assert not legacy.repo().initialized
        prop = legacy.init_trust(keys.root[:2], 2, keys.targets[:2], 2, carry_over=False)
        assert prop.complete and prop.release is None
        assert publish(legacy, tiny_bundle, keys) == 2  # after the legacy version
    finally:
        legacy.close()


def test_retrain_refuses_a_waiting_proposal_before_it_trains(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tiny_dataset: Path) -> None:
    from raccon.fleet.retrain import retrain

    fleet.publish(tiny_bundle, keys.targets[:1])
    with pytest.raises(TrustError, match="a proposal is waiting"):
        retrain(fleet, tiny_dataset, keys.targets[:1], epochs=1000)
    assert not list(fleet.store.tmp.iterdir())


def test_after_a_timestamp_key_compromise_rotating_the_online_keys_recovers(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tmp_path: Path) -> None:
    """The stolen key signed a timestamp naming snapshot 99: publishing is refused with what
    to do, and after ``rotate-root --rotate-online`` it works again."""
    from tuf.api.metadata import Metadata, MetaFile

    publish(fleet, tiny_bundle, keys)
    repo = fleet.repo()
    forged = repo.read("timestamp")
    forged.signed.version += 1
    forged.signed.snapshot_meta = MetaFile(version=99)
    forged.sign(repo.online_signer("timestamp"))
    (repo.meta_dir / "timestamp.json").write_bytes(forged.to_bytes())
    with pytest.raises(TrustError, match="ahead of this repository.*--rotate-online"):
        fleet.publish(tiny_bundle, keys.targets[:2])
    fleet.withdraw()
    new = make_keys(tmp_path / "new", n_root=0, prefix="new-")  # all the server's keys, at once
    version, renewal, _ = repo.rotate_root(
        [*keys.root[:2], *new.targets[:2]], targets_keys=[Keys.pub(k) for k in new.targets],
        rotate_online=True)
    assert version == 2 and renewal is not None and renewal.complete
    ts: Metadata = repo.read("timestamp")
    assert ts.signed.snapshot_meta.version == repo.latest_version("snapshot")
    assert publish(fleet, tiny_bundle, new) == 2


def test_new_targets_keys_must_sign_the_targets_in_the_same_rotation(
        fleet: Fleet, keys: Keys, tiny_bundle: Path, tmp_path: Path) -> None:
    publish(fleet, tiny_bundle, keys)
    new = make_keys(tmp_path / "new", n_root=0, prefix="new-")
    pubs = [Keys.pub(k) for k in new.targets]
    before = sorted(p.name for p in fleet.repo().meta_dir.iterdir())
    with pytest.raises(TrustError, match="signed again by 2 of them in this command"):
        fleet.repo().rotate_root([*keys.root[:2], new.targets[0]], targets_keys=pubs)
    assert sorted(p.name for p in fleet.repo().meta_dir.iterdir()) == before
    version, renewal, _ = fleet.repo().rotate_root([*keys.root[:2], *new.targets[:2]],
                                                   targets_keys=pubs)
    assert version == 2 and renewal is not None and renewal.complete
    repo = fleet.repo()
    md = repo.read("targets")
    repo.root_md().signed.verify_delegate("targets", md.signed_bytes, md.signatures)
    with pytest.raises(TrustError, match="not a targets key"):
        fleet.publish(tiny_bundle, keys.targets[:2])
    assert publish(fleet, tiny_bundle, new) == 2
