"""The vehicle's sync against a real local HTTP server laid out like the fleet server."""

from __future__ import annotations

import gzip
import json
import shutil
import socket
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from raccon.fleet.signing import (
    build_targets,
    generate_keypair,
    load_private_key,
    sign_metadata,
)
from raccon.onboard.bundle import load_bundle
from raccon.vehicle.sync import (
    RollbackError,
    SyncError,
    SyncResult,
    current_bundle_dir,
    installed_version,
    sync,
)

CREATED = datetime(2030, 1, 1, tzinfo=UTC)
EXPIRES = CREATED + timedelta(days=30)


def clock() -> datetime:
    return CREATED + timedelta(hours=1)


@pytest.fixture
def keys(tmp_path: Path) -> tuple[Ed25519PrivateKey, Path]:
    """(signing key of the server, the public key file the vehicle trusts)."""
    key_path, pub_path = generate_keypair(tmp_path / "keys")
    return load_private_key(key_path), pub_path


def publish(root: Path, bundle: Path, version: int, key: Ed25519PrivateKey, *,
            model_version: str | None = None, claim: str | None = None,
            expires: datetime = EXPIRES, latest: bool = True) -> dict[str, Any]:
    """Lay out ``bundle`` as ``version`` under the served tree; sign it; make it ``latest``.

    ``model_version`` rewrites the copied bundle's own model_version; ``claim`` puts another
    model_version into the signed metadata than the bundle's.
    """
    files = root / "v1" / "models" / str(version) / "files"
    shutil.copytree(bundle, files)
    if model_version is not None:
        meta = json.loads((files / "bundle.json").read_text())
        meta["model_version"] = model_version
        (files / "bundle.json").write_text(json.dumps(meta))
    signed = build_targets(version, {p.name: p for p in files.iterdir()},
                           model_version=claim or load_bundle(files).version,
                           created=CREATED, expires=expires)
    doc = sign_metadata(signed, key)
    if latest:
        (root / "v1" / "models" / "latest").write_text(json.dumps(doc))
    return doc


def served(root: Path, version: int, name: str) -> Path:
    return root / "v1" / "models" / str(version) / "files" / name


def assert_unchanged(models: Path, version: int | None) -> None:
    assert installed_version(models) == version
    assert not list(models.glob(".staging-*"))
    assert not list(models.glob(".current-*"))


@pytest.fixture
def synced_v1(file_server: tuple[str, Path], keys: tuple[Ed25519PrivateKey, Path],
              tiny_bundle: Path, tmp_path: Path) -> Path:
    """A models dir with version 1 installed from ``file_server``."""
    url, root = file_server
    publish(root, tiny_bundle, 1, keys[0])
    models = tmp_path / "models"
    assert sync(url, keys[1], models, now=clock).status == "installed"
    return models


def test_install_up_to_date_upgrade_and_rollback(file_server: tuple[str, Path],
                                                 keys: tuple[Ed25519PrivateKey, Path],
                                                 tiny_bundle: Path, tmp_path: Path) -> None:
    url, root = file_server
    key, trust = keys
    models = tmp_path / "models"
    v1 = publish(root, tiny_bundle, 1, key)
    model = load_bundle(tiny_bundle).version

    result = sync(url, trust, models, now=clock)
    assert result == SyncResult("installed", 1, model, result.message)
    assert "installed version 1" in result.message
    assert (models / "current").read_text().strip() == "1"
    assert installed_version(models) == 1
    assert current_bundle_dir(models) == models / "versions" / "1"
    assert load_bundle(current_bundle_dir(models)).version == model
    assert json.loads((models / "versions" / "1" / "metadata.json").read_text()) == v1
    assert sorted(p.name for p in (models / "versions" / "1").iterdir()) \
        == ["bundle.json", "metadata.json", "weights.npz"]

    shutil.rmtree(root / "v1" / "models" / "1")  # up to date: nothing is downloaded
    again = sync(url, trust, models, now=clock)
    assert (again.status, again.version, again.model_version) == ("up-to-date", 1, model)

    publish(root, tiny_bundle, 2, key, model_version="2-test")
    result = sync(url, trust, models, now=clock)
    assert (result.status, result.version, result.model_version) == ("installed", 2, "2-test")
    assert "replacing version 1" in result.message
    assert load_bundle(current_bundle_dir(models)).version == "2-test"
    assert (models / "versions" / "1").is_dir()  # the previous version stays on disk

    (root / "v1" / "models" / "latest").write_text(json.dumps(v1))
    with pytest.raises(RollbackError, match="server offers version 1, older than installed "
                                            "version 2: refusing a rollback"):
        sync(url, trust, models, now=clock)
    assert_unchanged(models, 2)


def test_tampered_file_is_refused(file_server: tuple[str, Path],
                                  keys: tuple[Ed25519PrivateKey, Path], tiny_bundle: Path,
                                  synced_v1: Path) -> None:
    url, root = file_server
    publish(root, tiny_bundle, 2, keys[0])
    weights = served(root, 2, "weights.npz")
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(SyncError, match=r"weights\.npz: sha256 mismatch \(tampered"):
        sync(url, keys[1], synced_v1, now=clock)
    assert_unchanged(synced_v1, 1)
    assert not (synced_v1 / "versions" / "2").exists()


@pytest.mark.parametrize("change, message", [
    (lambda b: b[:-10], r"weights\.npz: truncated download, \d+ of the signed \d+ bytes"),
    (lambda b: b + b"\0" * 10, r"weights\.npz: the server sent more than the signed"),
])
def test_wrong_length_is_refused(file_server: tuple[str, Path],
                                 keys: tuple[Ed25519PrivateKey, Path], tiny_bundle: Path,
                                 synced_v1: Path, change: Any, message: str) -> None:
    url, root = file_server
    publish(root, tiny_bundle, 2, keys[0])
    weights = served(root, 2, "weights.npz")
    weights.write_bytes(change(weights.read_bytes()))
    with pytest.raises(SyncError, match=message):
        sync(url, keys[1], synced_v1, now=clock)
    assert_unchanged(synced_v1, 1)


def test_untrusted_key_is_refused(file_server: tuple[str, Path],
                                  keys: tuple[Ed25519PrivateKey, Path], tiny_bundle: Path,
                                  tmp_path: Path) -> None:
    url, root = file_server
    publish(root, tiny_bundle, 1, Ed25519PrivateKey.from_private_bytes(bytes(range(32))))
    with pytest.raises(SyncError, match="not signed by the trusted key"):
        sync(url, keys[1], tmp_path / "models", now=clock)
    assert_unchanged(tmp_path / "models", None)


def test_expired_metadata_is_refused(file_server: tuple[str, Path],
                                     keys: tuple[Ed25519PrivateKey, Path], tiny_bundle: Path,
                                     synced_v1: Path) -> None:
    url, root = file_server
    publish(root, tiny_bundle, 2, keys[0])
    with pytest.raises(SyncError, match="version 2 expired at .*freeze attack"):
        sync(url, keys[1], synced_v1, now=lambda: EXPIRES + timedelta(seconds=1))
    assert_unchanged(synced_v1, 1)


def test_server_down_is_a_sync_error(keys: tuple[Ed25519PrivateKey, Path],
                                     tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    with pytest.raises(SyncError, match=f"GET {url}/v1/models/latest failed: ConnectError"):
        sync(url, keys[1], tmp_path / "models", now=clock, timeout_s=5.0)
    assert not (tmp_path / "models").exists()


def test_nothing_published_is_a_sync_error(file_server: tuple[str, Path],
                                           keys: tuple[Ed25519PrivateKey, Path],
                                           tmp_path: Path) -> None:
    url, _ = file_server
    with pytest.raises(SyncError, match=r"/v1/models/latest: HTTP 404 \(nothing published"):
        sync(url, keys[1], tmp_path / "models", now=clock)


@pytest.mark.parametrize("body", [b"<html>oops</html>", b"\xff\xfe", b"[" * 100_000])
def test_metadata_not_json_is_refused(file_server: tuple[str, Path],
                                      keys: tuple[Ed25519PrivateKey, Path], tmp_path: Path,
                                      body: bytes) -> None:
    url, root = file_server
    (root / "v1" / "models").mkdir(parents=True)
    (root / "v1" / "models" / "latest").write_bytes(body)
    with pytest.raises(SyncError, match="is not JSON"):
        sync(url, keys[1], tmp_path / "models", now=clock)


def test_malformed_metadata_is_refused(file_server: tuple[str, Path],
                                       keys: tuple[Ed25519PrivateKey, Path],
                                       tmp_path: Path) -> None:
    url, root = file_server
    (root / "v1" / "models").mkdir(parents=True)
    (root / "v1" / "models" / "latest").write_text('{"signed": 1}')
    with pytest.raises(SyncError, match="'signed' object"):
        sync(url, keys[1], tmp_path / "models", now=clock)


def test_size_limits(file_server: tuple[str, Path], keys: tuple[Ed25519PrivateKey, Path],
                     tiny_bundle: Path, tmp_path: Path) -> None:
    url, root = file_server
    publish(root, tiny_bundle, 1, keys[0])
    models = tmp_path / "models"
    with pytest.raises(SyncError, match="metadata from .* exceeds 100 bytes"):
        sync(url, keys[1], models, now=clock, max_metadata_bytes=100)
    limit = served(root, 1, "bundle.json").stat().st_size  # weights.npz is larger
    assert served(root, 1, "weights.npz").stat().st_size > limit
    with pytest.raises(SyncError, match=rf"weights\.npz: \d+ bytes exceeds the limit of {limit}"):
        sync(url, keys[1], models, now=clock, max_file_bytes=limit)
    assert_unchanged(models, None)


def test_model_version_must_match_the_signed_one(file_server: tuple[str, Path],
                                                 keys: tuple[Ed25519PrivateKey, Path],
                                                 tiny_bundle: Path, synced_v1: Path) -> None:
    url, root = file_server
    publish(root, tiny_bundle, 2, keys[0], claim="9-other")
    with pytest.raises(SyncError, match="model_version .* differs from the signed '9-other'"):
        sync(url, keys[1], synced_v1, now=clock)
    assert_unchanged(synced_v1, 1)


def test_unloadable_bundle_is_refused(file_server: tuple[str, Path],
                                      keys: tuple[Ed25519PrivateKey, Path], tiny_bundle: Path,
                                      synced_v1: Path) -> None:
    url, root = file_server
    files = root / "v1" / "models" / "2" / "files"
    shutil.copytree(tiny_bundle, files)
    signed = build_targets(2, {"bundle.json": files / "bundle.json"}, model_version="x",
                           created=CREATED, expires=EXPIRES)
    (root / "v1" / "models" / "latest").write_text(json.dumps(sign_metadata(signed, keys[0])))
    with pytest.raises(SyncError, match="version 2 is not a loadable bundle: .*weights.npz"):
        sync(url, keys[1], synced_v1, now=clock)
    assert_unchanged(synced_v1, 1)


def test_metadata_json_file_name_is_refused(file_server: tuple[str, Path],
                                            keys: tuple[Ed25519PrivateKey, Path],
                                            tmp_path: Path) -> None:
    url, root = file_server
    (tmp_path / "metadata.json").write_text("{}")
    signed = build_targets(1, {"metadata.json": tmp_path / "metadata.json"}, model_version="x",
                           created=CREATED, expires=EXPIRES)
    (root / "v1" / "models").mkdir(parents=True)
    (root / "v1" / "models" / "latest").write_text(json.dumps(sign_metadata(signed, keys[0])))
    with pytest.raises(SyncError, match="refusing file name 'metadata.json'"):
        sync(url, keys[1], tmp_path / "models", now=clock)
    assert_unchanged(tmp_path / "models", None)


def test_leftover_version_dir_is_replaced(file_server: tuple[str, Path],
                                          keys: tuple[Ed25519PrivateKey, Path],
                                          tiny_bundle: Path, synced_v1: Path) -> None:
    url, root = file_server
    leftover = synced_v1 / "versions" / "2"
    leftover.mkdir()
    (leftover / "junk").write_text("interrupted")
    publish(root, tiny_bundle, 2, keys[0])
    assert sync(url, keys[1], synced_v1, now=clock).status == "installed"
    assert installed_version(synced_v1) == 2
    assert not (leftover / "junk").exists()
    assert load_bundle(current_bundle_dir(synced_v1))


def test_bad_trust_key_is_a_sync_error(file_server: tuple[str, Path], tmp_path: Path) -> None:
    with pytest.raises(SyncError, match="missing.pub"):
        sync(file_server[0], tmp_path / "missing.pub", tmp_path / "models", now=clock)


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
    """Serves ``latest`` (the signed metadata in ``self.server.doc``) in a hostile way:
    ``trickle`` sends it a byte every 0.1 s (each within any read timeout); ``gzip``
    compresses it although identity was asked for."""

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
def hostile_server(keys: tuple[Ed25519PrivateKey, Path], tiny_bundle: Path,
                   tmp_path: Path) -> Iterator[ThreadingHTTPServer]:
    doc = publish(tmp_path / "www", tiny_bundle, 1, keys[0])
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Hostile)
    server.doc = json.dumps(doc).encode()  # type: ignore[attr-defined]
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
        hostile_server: ThreadingHTTPServer, keys: tuple[Ed25519PrivateKey, Path],
        tmp_path: Path, mode: str, why: str, within_s: float) -> None:
    """TUF's slow-retrieval attack: every byte arrives within the read timeout, the whole
    never does (its body, or its headers); the sync stops at its deadline and keeps what
    is installed."""
    hostile_server.mode = mode  # type: ignore[attr-defined]
    url = f"http://127.0.0.1:{hostile_server.server_address[1]}"
    t0 = time.monotonic()
    with pytest.raises(SyncError, match=why):
        sync(url, keys[1], tmp_path / "models", now=clock, timeout_s=5.0, deadline_s=1.0)
    assert time.monotonic() - t0 < within_s
    assert_unchanged(tmp_path / "models", None)


def test_a_compressed_answer_is_refused(hostile_server: ThreadingHTTPServer,
                                        keys: tuple[Ed25519PrivateKey, Path],
                                        tmp_path: Path) -> None:
    """The vehicle asks for the bytes as they are; a gzip answer (which could expand far
    beyond the signed length before the length is checked) is refused."""
    hostile_server.mode = "gzip"  # type: ignore[attr-defined]
    url = f"http://127.0.0.1:{hostile_server.server_address[1]}"
    with pytest.raises(SyncError, match="content coding 'gzip'"):
        sync(url, keys[1], tmp_path / "models", now=clock)
    assert_unchanged(tmp_path / "models", None)


def test_the_cli_takes_a_clock_for_tests(file_server: tuple[str, Path],
                                         keys: tuple[Ed25519PrivateKey, Path],
                                         tiny_bundle: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from raccon.cli import main

    url, root = file_server
    publish(root, tiny_bundle, 1, keys[0])
    args = ["vehicle", "sync", "--server", url, "--trust-key", str(keys[1]),
            "--models", str(tmp_path / "models")]
    assert main([*args, "--now", "2030-03-01T00:00:00Z"]) == 2  # after the expiry
    assert "expired" in capsys.readouterr().err
    assert main([*args, "--now", "2030-01-02"]) == 2
    assert "--now: got '2030-01-02'; give the time zone" in capsys.readouterr().err
    assert main([*args, "--now", "2030-01-02T00:00:00Z"]) == 0
    assert installed_version(tmp_path / "models") == 1
