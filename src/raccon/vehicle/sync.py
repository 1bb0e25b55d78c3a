"""Pull, verify and install the newest signed model bundle from the fleet server.

The vehicle trusts one Ed25519 public key. :func:`sync` fetches the latest metadata
(``GET {server}/v1/models/latest``), verifies it with :func:`raccon.fleet.signing.verify_metadata`
(signature, structure, expiry against freeze attacks), and compares its ``version`` with the
installed one: equal means up to date, lower is refused as a rollback. A newer version is
downloaded file by file (``GET {server}/v1/models/{N}/files/{name}``), each stream cut off as
soon as it exceeds the signed length and checked against the signed SHA-256, then loaded with
:func:`raccon.onboard.bundle.load_bundle` before it can become current.

Installed layout under the models directory ``DIR``::

    DIR/current               the installed version N (text), switched atomically
    DIR/versions/N/           bundle.json, weights.npz, metadata.json (the verified document)
    DIR/.staging-N-XXXX/      a download in progress, removed on any failure

Only the final ``os.replace`` of ``DIR/current`` changes what the vehicle runs, so a failure
or power loss at any point leaves the previous version installed. A plain ``raccon train``
bundle directory (``DIR/bundle.json``, no ``current``) is also accepted as installed model by
:func:`current_bundle_dir`. Concurrent syncs into one ``DIR`` are not supported.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

from raccon.fleet.signing import MetadataError, SigningError, load_public_key, verify_metadata
from raccon.fleet.store import fsync_dir
from raccon.onboard.bundle import BundleError, load_bundle
from raccon.vehicle.http import client as http_client

METADATA_FILE = "metadata.json"


class SyncError(RuntimeError):
    """A sync was refused or failed; the installed version is unchanged."""


class RollbackError(SyncError):
    """The server offers a version older than the installed one."""


@dataclass(frozen=True)
class SyncResult:
    """Outcome of a successful :func:`sync`: ``status`` is ``installed`` or ``up-to-date``."""

    status: str
    version: int
    model_version: str
    message: str


def installed_version(models_dir: Path) -> int | None:
    """The version named by ``DIR/current``, or None if nothing was synced yet."""
    path = Path(models_dir) / "current"
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as err:
        raise SyncError(f"{path} is unreadable: {err}") from None
    if not (text.strip().isascii() and text.strip().isdigit()) or int(text) < 1:
        raise SyncError(f"{path} is corrupt: {text[:40]!r} is not a version number")
    return int(text)


def current_bundle_dir(models_dir: Path) -> Path:
    """Directory of the bundle the vehicle should run (synced, or a plain trained bundle)."""
    models_dir = Path(models_dir)
    version = installed_version(models_dir)
    if version is not None:
        path = models_dir / "versions" / str(version)
        if not path.is_dir():
            raise SyncError(f"{models_dir}/current names version {version} but {path} is missing")
        return path
    if (models_dir / "bundle.json").is_file():
        return models_dir
    raise SyncError(f"no model is installed in {models_dir}: no 'current' and no bundle.json "
                    f"(run a sync or point to a trained bundle)")


def sync(server: str, trust_key: Path, models_dir: Path, *,
         now: Callable[[], datetime] | None = None, client: httpx.Client | None = None,
         timeout_s: float = 30.0, max_metadata_bytes: int = 1 << 20,
         max_file_bytes: int = 256 << 20, ca_cert: Path | None = None,
         deadline_s: float = 600.0) -> SyncResult:
    """Bring ``models_dir`` to the server's latest signed version (see the module docstring).

    ``now`` is the clock for the expiry check (default: the system clock in UTC); ``client`` an
    httpx client to use instead of a fresh one with ``timeout_s`` (the most a read may wait).
    The whole sync must end within ``deadline_s``: a server that trickles bytes, each
    within the read timeout, is cut off there (TUF's slow-retrieval attack). Responses are
    asked for without content coding (``Accept-Encoding: identity``), so a small signed
    length cannot hide a large decompression. Raises :class:`SyncError` (or
    :class:`RollbackError`) with the reason on any refusal.
    """
    if not deadline_s > 0:
        raise SyncError(f"deadline_s: got {deadline_s!r}; must be a positive number of seconds")
    deadline = time.monotonic() + deadline_s
    try:
        trusted = load_public_key(trust_key)
    except SigningError as err:
        raise SyncError(str(err)) from None
    models_dir = Path(models_dir)
    base = server.rstrip("/")
    own = client is None
    http = http_client(timeout_s, ca_cert) if client is None else client
    try:
        raw = _fetch(http, f"{base}/v1/models/latest", max_metadata_bytes, "metadata",
                     deadline)
        try:
            doc = json.loads(raw)
        except (ValueError, RecursionError) as err:  # bad JSON, bad UTF-8, huge integers
            raise SyncError(f"metadata from {base}/v1/models/latest is not JSON: {err}") from None
        try:
            signed = verify_metadata(doc, trusted, (now or _utc_now)())
        except MetadataError as err:
            raise SyncError(str(err)) from err
        version, model = int(signed["version"]), str(signed["model_version"])
        installed = installed_version(models_dir)
        _remove_stale_staging(models_dir)
        if installed == version:
            _same_content(models_dir, installed, signed)
            return SyncResult("up-to-date", version, model,
                              f"version {version} (model {model}) is already installed")
        if installed is not None and version < installed:
            raise RollbackError(f"server offers version {version}, older than installed version "
                                f"{installed}: refusing a rollback")
        _install(http, base, models_dir, signed, raw, max_file_bytes, deadline)
    finally:
        if own:
            http.close()
    return SyncResult("installed", version, model,
                      f"installed version {version} (model {model}) from {base}"
                      + ("" if installed is None else f", replacing version {installed}"))


def _utc_now() -> datetime:
    return datetime.now(UTC)


def _remove_stale_staging(models_dir: Path) -> None:
    """Remove downloads a crash or power loss interrupted (they were never current)."""
    if models_dir.is_dir():
        for p in models_dir.glob(".staging-*"):
            shutil.rmtree(p, ignore_errors=True)
        for p in models_dir.glob(".current-*"):
            p.unlink(missing_ok=True)


def _same_content(models_dir: Path, version: int, signed: dict[str, Any]) -> None:
    """The same version number must name the same files (a re-signed expiry is fine)."""
    try:
        doc = json.loads((models_dir / "versions" / str(version) / METADATA_FILE).read_bytes())
        mine = doc["signed"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # nothing recorded to compare with (a version installed by hand)
    if mine.get("files") != signed["files"] or mine.get("model_version") != signed[
            "model_version"]:
        raise SyncError(f"server offers version {version} with other files than the installed "
                        f"version {version}: refusing it (a version number names one content)")


def _install(http: httpx.Client, base: str, models_dir: Path, signed: dict[str, Any],
             raw_metadata: bytes, max_file_bytes: int, deadline: float) -> None:
    """Download into a staging dir, check it, then make it ``versions/N`` and current."""
    version = int(signed["version"])
    for name, info in signed["files"].items():
        if info["length"] > max_file_bytes:
            raise SyncError(f"{name}: {info['length']} bytes exceeds the limit of "
                            f"{max_file_bytes} bytes")
    models_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".staging-{version}-", dir=models_dir))
    try:
        for name, info in signed["files"].items():
            dest = _child(staging, name)
            url = f"{base}/v1/models/{version}/files/{quote(name, safe='')}"
            _download(http, url, dest, name, info["length"], info["sha256"], deadline)
        try:
            bundle = load_bundle(staging)
        except BundleError as err:
            raise SyncError(f"version {version} is not a loadable bundle: {err}") from None
        if bundle.version != signed["model_version"]:
            raise SyncError(f"version {version}: the bundle's model_version {bundle.version!r} "
                            f"differs from the signed {signed['model_version']!r}")
        _write_synced(staging / METADATA_FILE, raw_metadata)
        fsync_dir(staging)
        versions = models_dir / "versions"
        versions.mkdir(exist_ok=True)
        final = versions / str(version)
        if final.exists():  # left over from an interrupted attempt (it is not current)
            shutil.rmtree(final)
        os.replace(staging, final)
        fsync_dir(versions)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    fd, tmp = tempfile.mkstemp(prefix=".current-", dir=models_dir)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(f"{version}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, models_dir / "current")
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(models_dir)


def _child(folder: Path, name: str) -> Path:
    """``folder/name``, refusing any name that would land elsewhere or clash with ours."""
    path = folder / name
    if name in ("", ".", "..", METADATA_FILE) or name.startswith(".") or path.name != name \
            or path.resolve().parent != folder.resolve():
        raise SyncError(f"refusing file name {name!r}: it is not a plain bundle file name")
    return path


def _fetch(http: httpx.Client, url: str, limit: int, what: str, deadline: float) -> bytes:
    """GET ``url`` into memory, refusing more than ``limit`` bytes."""
    chunks: list[bytes] = []
    n = 0
    with _get(http, url, deadline) as body:
        for chunk in body:
            n += len(chunk)
            if n > limit:
                raise SyncError(f"{what} from {url} exceeds {limit} bytes")
            chunks.append(chunk)
    return b"".join(chunks)


def _download(http: httpx.Client, url: str, dest: Path, name: str, length: int,
              sha256: str, deadline: float) -> None:
    """Stream ``url`` into ``dest``, checking length (as it arrives) and hash (at the end)."""
    h, n = hashlib.sha256(), 0
    with _get(http, url, deadline) as body, dest.open("xb") as f:
        for chunk in body:
            n += len(chunk)
            if n > length:
                raise SyncError(f"{name}: the server sent more than the signed {length} bytes "
                                f"(tampered or wrong file)")
            h.update(chunk)
            f.write(chunk)
        f.flush()
        os.fsync(f.fileno())
    if n < length:
        raise SyncError(f"{name}: truncated download, {n} of the signed {length} bytes")
    if h.hexdigest() != sha256:
        raise SyncError(f"{name}: sha256 mismatch (tampered or corrupt download)")


@contextmanager
def _get(http: httpx.Client, url: str, deadline: float) -> Iterator[Iterator[bytes]]:
    """Stream a GET's body, as sent (no content coding); network errors (also mid-transfer),
    non-200, a content coding and passing ``deadline`` (``time.monotonic()``), while the
    headers arrive too, become SyncError."""
    if time.monotonic() > deadline:
        raise SyncError(f"GET {url}: the sync's deadline passed before it began")
    try:
        stream = http.stream("GET", url, headers={"Accept-Encoding": "identity"})
        resp = _headers_by(stream, deadline, url)
        try:
            if resp.status_code != 200:
                hint = " (nothing published?)" if resp.status_code == 404 else ""
                raise SyncError(f"GET {url}: HTTP {resp.status_code}{hint}")
            coding = resp.headers.get("content-encoding", "identity").lower()
            if coding != "identity":
                raise SyncError(f"GET {url}: the server answered with content coding "
                                f"{coding!r}, which was not asked for")
            yield _until(resp.iter_raw(), deadline, url)
        finally:
            stream.__exit__(None, None, None)
    except (httpx.HTTPError, httpx.InvalidURL) as err:
        raise SyncError(f"GET {url} failed: {type(err).__name__}: {err}") from None


def _headers_by(stream: Any, deadline: float, url: str) -> httpx.Response:
    """Enter ``stream`` (send the request, read the response's headers) in a thread of its
    own, waiting for it no later than ``deadline``: a server that sends its headers a byte
    at a time, each within the read timeout, is given up on then. The abandoned thread, and
    its connection, last until the server stops sending or the read timeout passes (a
    blocked read cannot be interrupted from another thread); it holds nothing of the
    vehicle's."""
    box: dict[str, Any] = {}

    def enter() -> None:
        try:
            box["resp"] = stream.__enter__()
        except BaseException as err:  # handed to the caller's thread
            box["err"] = err

    worker = threading.Thread(target=enter, daemon=True, name="sync-headers")
    worker.start()
    worker.join(max(0.0, deadline - time.monotonic()))
    if worker.is_alive():
        raise SyncError(f"GET {url}: the sync's deadline passed while the server sent its "
                        "headers (a slow-retrieval attack, or a bad link)")
    if "err" in box:
        raise box["err"]
    resp: httpx.Response = box["resp"]
    return resp


def _until(chunks: Iterator[bytes], deadline: float, url: str) -> Iterator[bytes]:
    for chunk in chunks:
        if time.monotonic() > deadline:
            raise SyncError(f"GET {url}: the sync's deadline passed (the server sends too "
                            "slowly: a slow-retrieval attack, or a bad link)")
        yield chunk


def _write_synced(path: Path, data: bytes) -> None:
    with path.open("xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())

