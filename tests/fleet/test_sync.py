"""The vehicle's sync (python-tuf's Updater over httpx) against a real HTTP server on loopback
serving a mirror of a fleet's TUF repository. The TUF threat list, through the fleet's own
server, is in test_tuf_threats.py."""

from __future__ import annotations

import gzip
import json
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest
from tuf.api.metadata import Metadata

from raccon.fleet.service import Fleet
from raccon.onboard.bundle import load_bundle
from raccon.vehicle.sync import (
    RollbackError,
    SyncError,
    SyncResult,
    current_bundle_dir,
    installed_version,
    sync,
)
from tests.fleet.trust import Keys, init_trust, make_keys, publish, root_file, variant


def mirror(store: Path, www: Path) -> None:
    """Lay the store's repository out as the fleet server's URLs, as a static mirror."""
    shutil.rmtree(www / "v1", ignore_errors=True)
    tuf = www / "v1" / "tuf"
    shutil.copytree(store / "tuf" / "metadata", tuf / "metadata")
    shutil.copytree(store / "tuf" / "targets", tuf / "targets")
    latest = max(int(p.name.split(".")[0]) for p in (tuf / "metadata").glob("*.targets.json"))
    md = Metadata.from_file(str(tuf / "metadata" / f"{latest}.targets.json"))
    for path, info in md.signed.targets.items():
        if path.startswith("models/"):
            _, n, name = path.split("/")
            dest = tuf / "targets" / "models" / n / f"{info.hashes['sha256']}.{name}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(store / "models" / n / name, dest)


def served(www: Path, version: int, name: str) -> Path:
    [path] = (www / "v1" / "tuf" / "targets" / "models" / str(version)).glob(f"*.{name}")
    return path


def assert_unchanged(models: Path, version: int | None) -> None:
    assert installed_version(models) == version
    assert not list(models.glob(".staging-*"))
    assert not list(models.glob(".current-*"))


@pytest.fixture
def synced_v1(file_server: tuple[str, Path], fleet: Fleet, keys: Keys, tiny_bundle: Path,
              tmp_path: Path) -> Path:
    """A models dir with version 1 installed from ``file_server``."""
    url, www = file_server
    publish(fleet, tiny_bundle, keys)
    mirror(fleet.store.root, www)
    models = tmp_path / "models"
    assert sync(url, models, trust_root=root_file(fleet.store.root)).status == "installed"
    return models


def test_install_up_to_date_upgrade(file_server: tuple[str, Path], fleet: Fleet, keys: Keys,
                                    tiny_bundle: Path, tmp_path: Path) -> None:
    url, www = file_server
    models = tmp_path / "models"
    publish(fleet, tiny_bundle, keys)
    mirror(fleet.store.root, www)
    model = load_bundle(tiny_bundle).version
    anchor = root_file(fleet.store.root)

    result = sync(url, models, trust_root=anchor)
    assert result == SyncResult("installed", 1, model, result.message)
    assert "installed version 1" in result.message
    assert (models / "current").read_text().strip() == "1"
    assert current_bundle_dir(models) == models / "versions" / "1"
    assert load_bundle(current_bundle_dir(models)).version == model
    release = json.loads((models / "versions" / "1" / "release.json").read_text())
    assert release == {"version": 1, "model_version": model,
                       "files": ["bundle.json", "weights.npz"], "source": tiny_bundle.name}
    assert sorted(p.name for p in (models / "versions" / "1").iterdir()) \
        == ["bundle.json", "release.json", "weights.npz"]
    assert (models / "tuf" / "root.json").is_file()  # the anchor from now on

    shutil.rmtree(www / "v1" / "tuf" / "targets" / "models")  # up to date: no download
    again = sync(url, models)  # no --trust-root: the root trusted last time
    assert (again.status, again.version, again.model_version) == ("up-to-date", 1, model)

    publish(fleet, variant(tiny_bundle, tmp_path / "b2", "2-test"), keys)
    mirror(fleet.store.root, www)
    result = sync(url, models)
    assert (result.status, result.version, result.model_version) == ("installed", 2, "2-test")
    assert "replacing version 1" in result.message
    assert load_bundle(current_bundle_dir(models)).version == "2-test"
    assert (models / "versions" / "1").is_dir()  # the previous version stays on disk


def test_a_lower_version_is_refused_as_a_rollback(file_server: tuple[str, Path],
                                                  fleet: Fleet, keys: Keys,
                                                  tiny_bundle: Path, tmp_path: Path) -> None:
    """A vehicle with version 2 installed, whose TUF state was lost, meets a validly signed
    release 1 (another store of the same keys, say): the version number still protects it."""
    url, www = file_server
    models = tmp_path / "models"
    publish(fleet, tiny_bundle, keys)
    publish(fleet, variant(tiny_bundle, tmp_path / "b2", "2-test"), keys)
    mirror(fleet.store.root, www)
    assert sync(url, models, trust_root=root_file(fleet.store.root)).version == 2
    other = Fleet(None, tmp_path / "other")
    try:
        init_trust(other, keys)
        publish(other, tiny_bundle, keys)
        mirror(other.store.root, www)
        shutil.rmtree(models / "tuf")
        with pytest.raises(RollbackError, match="offers version 1, older than the installed "
                                                "version 2: refusing a rollback"):
            sync(url, models, trust_root=root_file(other.store.root))
    finally:
        other.close()
    assert_unchanged(models, 2)


def test_tampered_file_is_refused(file_server: tuple[str, Path], fleet: Fleet, keys: Keys,
                                  tiny_bundle: Path, synced_v1: Path, tmp_path: Path) -> None:
    url, www = file_server
    publish(fleet, variant(tiny_bundle, tmp_path / "b2", "2-test"), keys)
    mirror(fleet.store.root, www)
    weights = served(www, 2, "weights.npz")
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(SyncError, match=r"length or hash differs from the signed one"):
        sync(url, synced_v1)
    assert_unchanged(synced_v1, 1)
    assert not (synced_v1 / "versions" / "2").exists()


@pytest.mark.parametrize("change, message", [
    (lambda b: b[:-10], r"length or hash differs from the signed one"),
    (lambda b: b + b"\0" * 10, r"longer than allowed \(endless data\)"),
])
def test_wrong_length_is_refused(file_server: tuple[str, Path], fleet: Fleet, keys: Keys,
                                 tiny_bundle: Path, synced_v1: Path, tmp_path: Path,
                                 change: Any, message: str) -> None:
    url, www = file_server
    publish(fleet, variant(tiny_bundle, tmp_path / "b2", "2-test"), keys)
    mirror(fleet.store.root, www)
    weights = served(www, 2, "weights.npz")
    weights.write_bytes(change(weights.read_bytes()))
    with pytest.raises(SyncError, match=message):
        sync(url, synced_v1)
    assert_unchanged(synced_v1, 1)


def test_another_fleets_root_is_refused(file_server: tuple[str, Path], fleet: Fleet,
                                        keys: Keys, tiny_bundle: Path, tmp_path: Path) -> None:
    url, www = file_server
    publish(fleet, tiny_bundle, keys)
    mirror(fleet.store.root, www)
    other = Fleet(None, tmp_path / "other")
    try:
        init_trust(other, make_keys(tmp_path / "other-keys"))
        with pytest.raises(SyncError, match="threshold of valid signatures"):
            sync(url, tmp_path / "models", trust_root=root_file(other.store.root))
    finally:
        other.close()
    assert_unchanged(tmp_path / "models", None)


def test_server_down_is_a_sync_error(fleet: Fleet, tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    with pytest.raises(SyncError, match=f"GET {url}/v1/tuf/metadata/2.root.json failed: "
                                        "ConnectError"):
        sync(url, tmp_path / "models", trust_root=root_file(fleet.store.root), timeout_s=5.0)
    assert_unchanged(tmp_path / "models", None)


def test_nothing_served_is_a_sync_error(file_server: tuple[str, Path], fleet: Fleet,
                                        tmp_path: Path) -> None:
    url, _ = file_server
    with pytest.raises(SyncError, match=r"timestamp.json: HTTP 404 \(nothing published"):
        sync(url, tmp_path / "models", trust_root=root_file(fleet.store.root))


def test_nothing_released_is_a_sync_error(file_server: tuple[str, Path], fleet: Fleet,
                                          tmp_path: Path) -> None:
    url, www = file_server
    mirror(fleet.store.root, www)  # the empty targets of trust-init
    with pytest.raises(SyncError, match="name no release"):
        sync(url, tmp_path / "models", trust_root=root_file(fleet.store.root))
    assert_unchanged(tmp_path / "models", None)


@pytest.mark.parametrize("body", [b"<html>oops</html>", b"\xff\xfe", b"[" * 10_000])
def test_metadata_not_json_is_refused(file_server: tuple[str, Path], fleet: Fleet,
                                      keys: Keys, tiny_bundle: Path, tmp_path: Path,
                                      body: bytes) -> None:
    url, www = file_server
    publish(fleet, tiny_bundle, keys)
    mirror(fleet.store.root, www)
    (www / "v1" / "tuf" / "metadata" / "timestamp.json").write_bytes(body)
    with pytest.raises(SyncError, match="refusing the fleet's metadata"):
        sync(url, tmp_path / "models", trust_root=root_file(fleet.store.root))
    assert_unchanged(tmp_path / "models", None)


def test_size_limits(file_server: tuple[str, Path], fleet: Fleet, keys: Keys,
                     tiny_bundle: Path, tmp_path: Path) -> None:
    url, www = file_server
    publish(fleet, tiny_bundle, keys)
    mirror(fleet.store.root, www)
    models, anchor = tmp_path / "models", root_file(fleet.store.root)
    with pytest.raises(SyncError, match="longer than allowed"):
        sync(url, models, trust_root=anchor, max_metadata_bytes=300)
    limit = served(www, 1, "bundle.json").stat().st_size  # weights.npz is larger
    assert served(www, 1, "weights.npz").stat().st_size > limit
    with pytest.raises(SyncError, match=rf"weights\.npz: \d+ bytes exceeds the limit of {limit}"):
        sync(url, models, trust_root=anchor, max_file_bytes=limit)
    assert_unchanged(models, None)


def _propose(fleet: Fleet, keys: Keys, version: int, model_version: str,
             files: dict[str, Path]) -> None:
    """A release the fleet's service would not make (signed by the threshold all the same)."""
    repo = fleet.repo()
    final = fleet.store.model_dir(version)
    final.mkdir()
    for name, src in files.items():
        shutil.copyfile(src, final / name)
    prop = repo.propose_release(version, model_version, {n: final / n for n in files}, "x",
                                repo.signers(keys.targets[:2]), {})
    assert prop.complete


def test_model_version_must_match_the_signed_one(file_server: tuple[str, Path], fleet: Fleet,
                                                 keys: Keys, tiny_bundle: Path,
                                                 synced_v1: Path) -> None:
    url, www = file_server
    _propose(fleet, keys, 2, "9-other", {p.name: p for p in tiny_bundle.iterdir()})
    mirror(fleet.store.root, www)
    with pytest.raises(SyncError, match="model_version .* differs from the signed '9-other'"):
        sync(url, synced_v1)
    assert_unchanged(synced_v1, 1)


def test_unloadable_bundle_is_refused(file_server: tuple[str, Path], fleet: Fleet,
                                      keys: Keys, tiny_bundle: Path, synced_v1: Path) -> None:
    url, www = file_server
    _propose(fleet, keys, 2, "x", {"bundle.json": tiny_bundle / "bundle.json"})
    mirror(fleet.store.root, www)
    with pytest.raises(SyncError, match="version 2 is not a loadable bundle: .*weights.npz"):
        sync(url, synced_v1)
    assert_unchanged(synced_v1, 1)


@pytest.mark.parametrize("name", ["release.json", "tuf", ".hidden"])
def test_a_file_name_of_ours_is_refused(file_server: tuple[str, Path], fleet: Fleet,
                                        keys: Keys, tiny_bundle: Path, synced_v1: Path,
                                        name: str) -> None:
    url, www = file_server
    _propose(fleet, keys, 2, "x", {name: tiny_bundle / "bundle.json"})
    mirror(fleet.store.root, www)
    with pytest.raises(SyncError, match=f"refusing file name '{name}'"):
        sync(url, synced_v1)
    assert_unchanged(synced_v1, 1)


def test_leftover_version_dir_is_replaced(file_server: tuple[str, Path], fleet: Fleet,
                                          keys: Keys, tiny_bundle: Path, synced_v1: Path,
                                          tmp_path: Path) -> None:
    url, www = file_server
    leftover = synced_v1 / "versions" / "2"
    leftover.mkdir()
    (leftover / "junk").write_text("interrupted")
    publish(fleet, variant(tiny_bundle, tmp_path / "b2", "2-test"), keys)
    mirror(fleet.store.root, www)
    assert sync(url, synced_v1).status == "installed"
    assert installed_version(synced_v1) == 2
    assert not (leftover / "junk").exists()
    assert load_bundle(current_bundle_dir(synced_v1))


def test_a_bad_trust_anchor_is_a_sync_error(file_server: tuple[str, Path],
                                            tmp_path: Path) -> None:
    with pytest.raises(SyncError, match="cannot read the trusted root .*missing.json"):
        sync(file_server[0], tmp_path / "models", trust_root=tmp_path / "missing.json")
    with pytest.raises(SyncError, match="missing.pub"):
        sync(file_server[0], tmp_path / "models", trust_key=tmp_path / "missing.pub")
    (tmp_path / "garbage.json").write_text("{}")
    with pytest.raises(SyncError, match="the trusted root given is not valid root metadata"):
        sync(file_server[0], tmp_path / "models", trust_root=tmp_path / "garbage.json")
    with pytest.raises(SyncError, match="no trust anchor"):
        sync(file_server[0], tmp_path / "models")
    with pytest.raises(SyncError, match="not both"):
        sync(file_server[0], tmp_path / "models", trust_root=tmp_path / "garbage.json",
             trust_key=tmp_path / "missing.pub")


def test_an_unreadable_cached_root_says_to_give_the_root_again(
        file_server: tuple[str, Path], synced_v1: Path) -> None:
    url, _ = file_server
    root = synced_v1 / "tuf" / "root.json"
    root.resolve().write_bytes(root.read_bytes()[:50])  # a truncated cache (power loss)
    with pytest.raises(SyncError, match="unreadable .*give the fleet's root.json again with "
                                        "--trust-root"):
        sync(url, synced_v1)
    assert_unchanged(synced_v1, 1)


def test_current_bundle_dir(tiny_bundle: Path, synced_v1: Path, tmp_path: Path) -> None:
    assert current_bundle_dir(tiny_bundle) == tiny_bundle  # a plain `raccon train` bundle
    assert installed_version(tiny_bundle) is None
    assert current_bundle_dir(synced_v1) == synced_v1 / "versions" / "1"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SyncError, match="no model is installed"):
        current_bundle_dir(empty)
    (empty / "current").write_text("three")
    with pytest.raises(SyncError, match="current is corrupt"):
        installed_version(empty)
    (empty / "current").write_text("3\n")
    with pytest.raises(SyncError, match="names version 3 but .* is missing"):
        current_bundle_dir(empty)


class _Hostile(BaseHTTPRequestHandler):
    """Answers every GET with ``self.server.doc`` in a hostile way: ``trickle`` sends it a
    byte every 0.1 s (each within any read timeout); ``headers`` sends a header line that
    never ends; ``gzip`` compresses it although identity was asked for."""

    def log_message(self, *args: Any) -> None:
        pass

    def do_GET(self) -> None:  # noqa: N802
        body = self.server.doc  # type: ignore[attr-defined]
        mode = self.server.mode  # type: ignore[attr-defined]
        if mode == "headers":  # a header line a byte at a time, for ever
            try:
                self.wfile.write(b"HTTP/1.1 200 OK\r\nX-Pad: ")
                for _ in range(200):
                    self.wfile.write(b"a")
                    self.wfile.flush()
                    time.sleep(0.1)
            except (BrokenPipeError, ConnectionResetError):
                pass
            return
        self.send_response(200)
        if mode == "gzip":
            body = gzip.compress(body)
            self.send_header("Content-Encoding", "gzip")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        try:
            if mode == "trickle":
                for i in range(len(body)):
                    self.wfile.write(body[i:i + 1])
                    self.wfile.flush()
                    time.sleep(0.1)
            else:
                self.wfile.write(body)
        except (BrokenPipeError, ConnectionResetError):
            pass


@pytest.fixture
def hostile_server(fleet: Fleet, keys: Keys, tiny_bundle: Path
                   ) -> Iterator[ThreadingHTTPServer]:
    publish(fleet, tiny_bundle, keys)
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hostile)
    server.doc = (fleet.store.root / "tuf" / "metadata" / "timestamp.json").read_bytes()  # type: ignore[attr-defined]
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.01},
                              daemon=True)
    thread.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.parametrize(("mode", "why", "within_s"), [
    ("trickle", "deadline passed.*slow-retrieval", 3.0),  # the body, a byte at a time
    ("headers", "deadline passed while the server sent its headers", 2.0),
])
def test_a_server_that_trickles_is_cut_off_at_the_deadline(
        hostile_server: ThreadingHTTPServer, fleet: Fleet, tmp_path: Path, mode: str,
        why: str, within_s: float) -> None:
    """TUF's slow-retrieval attack: every byte arrives within the read timeout, the whole
    never does (its body, or its headers); the sync stops at its deadline and keeps what
    is installed."""
    hostile_server.mode = mode  # type: ignore[attr-defined]
    url = f"http://127.0.0.1:{hostile_server.server_address[1]}"
    t0 = time.monotonic()
    with pytest.raises(SyncError, match=why):
        sync(url, tmp_path / "models", trust_root=root_file(fleet.store.root), timeout_s=5.0,
             deadline_s=1.0)
    assert time.monotonic() - t0 < within_s
    assert_unchanged(tmp_path / "models", None)


def test_a_compressed_answer_is_refused(hostile_server: ThreadingHTTPServer, fleet: Fleet,
                                        tmp_path: Path) -> None:
    """The vehicle asks for the bytes as they are; a gzip answer (which could expand far
    beyond the signed length before the length is checked) is refused."""
    hostile_server.mode = "gzip"  # type: ignore[attr-defined]
    url = f"http://127.0.0.1:{hostile_server.server_address[1]}"
    with pytest.raises(SyncError, match="content coding 'gzip'"):
        sync(url, tmp_path / "models", trust_root=root_file(fleet.store.root))
    assert_unchanged(tmp_path / "models", None)
