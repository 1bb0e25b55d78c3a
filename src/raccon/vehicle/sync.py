"""Pull, verify and install the newest model version through The Update Framework.

The vehicle runs python-tuf's ``Updater`` against the fleet's repository
(:mod:`raccon.fleet.tuf_repo`; ``{server}/v1/tuf/metadata/`` and ``/v1/tuf/targets/``), over
httpx through :class:`HttpxFetcher` (the fleet's CA, ``Accept-Encoding: identity``, and one
deadline for the whole sync). The Updater walks the root chain (each new root signed by a
threshold of the old one's keys and of its own), then checks timestamp, snapshot and targets:
signatures and thresholds, versions never going back, expiry, lengths and hashes. The signed
``release.json`` names the version ``N``, its model and its files; each file is downloaded
with its signed length and hash, the whole is loaded with
:func:`raccon.onboard.bundle.load_bundle`, and only then does it become current. A version
below the installed one is refused as a rollback.

The trust anchor is the fleet's ``root.json`` (``trust_root``, from ``raccon fleet
trust-init``); after the first sync the root the vehicle last trusted (``DIR/tuf/root.json``)
is. A vehicle from before TUF, which trusts one Ed25519 key (``signing.pub``), takes the
first root from the fleet's *handover* instead: the root's hash, signed by that key.

Installed layout under the models directory ``DIR``::

    DIR/current               the installed version N (text), switched atomically
    DIR/versions/N/           bundle.json, weights.npz, release.json (the verified release)
    DIR/tuf/                  the Updater's trusted metadata (root history, timestamp, ...)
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

import httpx
from tuf.api import exceptions as tuf_exceptions
from tuf.api.metadata import TargetFile
from tuf.api.serialization import DeserializationError
from tuf.ngclient import FetcherInterface, Updater, UpdaterConfig

from raccon.fleet.signing import MetadataError, SigningError, load_public_key, verify_handover
from raccon.fleet.store import fsync_path
from raccon.fleet.tuf_repo import RELEASE
from raccon.onboard.bundle import BundleError, load_bundle
from raccon.vehicle.http import client as http_client

TUF_DIR = "tuf"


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


def sync(server: str, models_dir: Path, *, trust_root: Path | None = None,
         trust_key: Path | None = None, now: Callable[[], datetime] | None = None,
         client: httpx.Client | None = None, timeout_s: float = 30.0,
         max_metadata_bytes: int = 1 << 20, max_file_bytes: int = 256 << 20,
         ca_cert: Path | None = None, deadline_s: float = 600.0) -> SyncResult:
    """Bring ``models_dir`` to the fleet's latest version (see the module docstring).

    ``trust_root`` is the fleet's root metadata (needed for the first sync unless
    ``trust_key``, the earlier format's ``signing.pub``, takes it from the handover); ``now``
    the clock that expiry is checked against (default: the system clock in UTC); ``client``
    an httpx client to use instead of a fresh one with ``timeout_s`` (the most a read may
    wait). The whole sync must end within ``deadline_s``: a server that trickles bytes, each
    within the read timeout, is cut off there (TUF's slow-retrieval attack). No metadata
    file may exceed ``max_metadata_bytes``, no model file ``max_file_bytes``. Raises
    :class:`SyncError` (or :class:`RollbackError`) with the reason on any refusal.
    """
    if not deadline_s > 0:
        raise SyncError(f"deadline_s: got {deadline_s!r}; must be a positive number of seconds")
    deadline = time.monotonic() + deadline_s
    models_dir = Path(models_dir)
    base = server.rstrip("/")
    clock = now or _utc_now
    own = client is None
    http = http_client(timeout_s, ca_cert) if client is None else client
    fetcher = HttpxFetcher(http, deadline)
    try:
        tuf_dir = models_dir / TUF_DIR
        bootstrap = _trust_anchor(tuf_dir, trust_root, trust_key, base, fetcher, clock,
                                  max_metadata_bytes)
        installed = installed_version(models_dir)
        _remove_stale_staging(models_dir)
        models_dir.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=models_dir))
        try:
            with _refusals(base):
                updater = _updater(tuf_dir, base, fetcher, bootstrap, clock, max_metadata_bytes)
                release = _release(updater, staging)
                version, model = release["version"], release["model_version"]
                targets = _file_targets(updater, release, max_file_bytes)
                if installed == version:
                    _same_content(updater, models_dir, version, targets)
                    return SyncResult("up-to-date", version, model,
                                      f"version {version} (model {model}) is already installed")
                if installed is not None and version < installed:
                    raise RollbackError(f"the fleet offers version {version}, older than the "
                                        f"installed version {installed}: refusing a rollback")
                for name, info in targets.items():
                    updater.download_target(info, str(_child(staging, name)))
            _install(models_dir, staging, release)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    finally:
        fetcher.close()
        if own:
            http.close()
    return SyncResult("installed", version, model,
                      f"installed version {version} (model {model}) from {base}"
                      + ("" if installed is None else f", replacing version {installed}"))


class HttpxFetcher(FetcherInterface):
    """python-tuf's fetcher over an httpx client: no content coding, one deadline for all.

    python-tuf stops reading a download that passes its length limit and drops the
    iterator unclosed. Left to the garbage collector, its clean-up would run in whatever
    thread the collector interrupts, and could wait there on a lock of httpx's connection
    pool that the interrupted thread holds (a deadlock seen in the endless-data test). So
    every response is closed here, in the caller's thread: when its body ends or fails,
    when the next download starts (python-tuf downloads one at a time), and by
    :meth:`close` at the end of the sync.
    """

    def __init__(self, http: httpx.Client, deadline: float) -> None:
        self.http, self.deadline = http, deadline
        self._open: list[_Body] = []

    def _fetch(self, url: str) -> Iterator[bytes]:
        self.close()
        cm = _get(self.http, url, self.deadline)
        body = _Body(cm, cm.__enter__(), self)
        self._open.append(body)
        return body

    def close(self) -> None:
        """Close every response still open (errors in closing are of no interest now)."""
        while self._open:
            try:
                self._open.pop().release(None)
            except Exception:  # noqa: BLE001, S110 - the download is over either way
                pass


class _Body:
    """A response's chunks; the response is closed when they end or fail (see above)."""

    def __init__(self, cm: Any, chunks: Iterator[bytes], owner: HttpxFetcher) -> None:
        self.cm, self.chunks, self.owner, self.done = cm, chunks, owner, False

    def __iter__(self) -> _Body:
        return self

    def __next__(self) -> bytes:
        try:
            return next(self.chunks)
        except StopIteration:
            self.release(None)
            raise
        except BaseException as err:
            self.release(err)  # raises httpx errors as SyncError (it never suppresses one)
            raise

    def release(self, err: BaseException | None) -> None:
        if self.done:
            return
        self.done = True
        if self in self.owner._open:
            self.owner._open.remove(self)
        close = getattr(self.chunks, "close", None)
        if close is not None:
            close()
        if err is None:
            self.cm.__exit__(None, None, None)
        else:
            self.cm.__exit__(type(err), err, err.__traceback__)


def _trust_anchor(tuf_dir: Path, trust_root: Path | None, trust_key: Path | None, base: str,
                  fetcher: HttpxFetcher, clock: Callable[[], datetime], limit: int
                  ) -> bytes | None:
    """Root bytes to start from, or None to start from the root trusted last time."""
    if trust_root is not None and trust_key is not None:
        raise SyncError("give --trust-root or --trust-key, not both: the root, once a "
                        "vehicle has it, is what it trusts")
    if trust_root is not None:
        try:
            return Path(trust_root).read_bytes()
        except OSError as err:
            raise SyncError(f"cannot read the trusted root {trust_root}: "
                            f"{err.strerror or err}") from None
    if (tuf_dir / "root.json").is_file():
        return None
    if trust_key is None:
        raise SyncError("no trust anchor: give the fleet's root.json (--trust-root), or, for "
                        "a vehicle provisioned before TUF, the fleet's signing.pub "
                        "(--trust-key)")
    try:
        key = load_public_key(trust_key)
    except SigningError as err:
        raise SyncError(str(err)) from None
    url = f"{base}/v1/tuf/handover.json"
    with _refusals(base):
        try:
            raw = fetcher.download_bytes(url, limit)
        except tuf_exceptions.DownloadHTTPError as err:
            if err.status_code != 404:
                raise
            raise SyncError(f"{url}: this fleet has no handover from its earlier signing key; "
                            "give the vehicle the fleet's root.json (--trust-root)") from None
        try:
            doc = json.loads(raw)
        except (ValueError, RecursionError) as err:
            raise SyncError(f"the handover from {url} is not JSON: {err}") from None
        try:
            entry = verify_handover(doc, key, clock())
        except MetadataError as err:
            raise SyncError(str(err)) from err
        root_url = f"{base}/v1/tuf/metadata/{entry['version']}.root.json"
        root = fetcher.download_bytes(root_url, entry["length"])
    if len(root) != entry["length"] or hashlib.sha256(root).hexdigest() != entry["sha256"]:
        raise SyncError(f"{root_url} does not match the handover's signed length and hash")
    return root


def _updater(tuf_dir: Path, base: str, fetcher: HttpxFetcher, bootstrap: bytes | None,
             clock: Callable[[], datetime], limit: int) -> Updater:
    tuf_dir.mkdir(parents=True, exist_ok=True)
    config = UpdaterConfig(root_max_length=limit, timestamp_max_length=min(limit, 16384),
                           snapshot_max_length=limit, targets_max_length=limit)
    try:
        updater = Updater(str(tuf_dir), f"{base}/v1/tuf/metadata/", None,
                          f"{base}/v1/tuf/targets/", fetcher, config, bootstrap=bootstrap)
    except (OSError, tuf_exceptions.RepositoryError, DeserializationError) as err:
        if bootstrap is not None:
            raise SyncError(f"the trusted root given is not valid root metadata: "
                            f"{type(err).__name__}: {err}") from None
        raise SyncError(f"the root this vehicle trusted last ({tuf_dir / 'root.json'}) is "
                        f"unreadable ({type(err).__name__}: {err}): give the fleet's root.json "
                        "again with --trust-root") from None
    # python-tuf reads the clock once, when the Updater is made; a test clock replaces it
    # (the Updater has no public way to take one; tuf is pinned below 8, where it is so)
    trusted = getattr(updater, "_trusted_set", None)
    if trusted is None or not hasattr(trusted, "reference_time"):
        raise SyncError("this python-tuf has no reference time to set: install tuf 7")
    trusted.reference_time = clock()
    updater.refresh()
    return updater


def _release(updater: Updater, staging: Path) -> dict[str, Any]:
    """The signed release pointer, downloaded, checked and parsed."""
    info = updater.get_targetinfo(RELEASE)
    if info is None:
        raise SyncError("the fleet's targets name no release (nothing published yet)")
    path = updater.download_target(info, str(staging / RELEASE))
    try:
        release = json.loads(Path(path).read_bytes())
    except (ValueError, RecursionError) as err:
        raise SyncError(f"the signed {RELEASE} is not JSON: {err}") from None
    ok = (isinstance(release, dict) and _is_int(release.get("version"))
          and release["version"] >= 1 and isinstance(release.get("model_version"), str)
          and release["model_version"] and isinstance(release.get("files"), list)
          and release["files"] and all(isinstance(n, str) for n in release["files"]))
    if not ok:
        raise SyncError(f"the signed {RELEASE} must hold a version >= 1, a model_version and "
                        f"a non-empty list of file names; got {str(release)[:200]}")
    return dict(release)


def _file_targets(updater: Updater, release: dict[str, Any], limit: int
                  ) -> dict[str, TargetFile]:
    out = {}
    for name in release["files"]:
        _child(Path("."), name)  # a plain file name, or refused
        info = updater.get_targetinfo(f"models/{release['version']}/{name}")
        if info is None:
            raise SyncError(f"release {release['version']} names {name!r}, which the signed "
                            "targets do not list")
        if info.length > limit:
            raise SyncError(f"{name}: {info.length} bytes exceeds the limit of {limit} bytes")
        out[name] = info
    return out


#: what python-tuf refused, by its error (the first that matches: subclasses first), and why
_REPOSITORY_REFUSALS: tuple[tuple[type[Exception], str, str], ...] = (
    (tuf_exceptions.ExpiredMetadataError, "expired metadata",
     " (a freeze attack or a stale server)"),
    (tuf_exceptions.BadVersionNumberError, "metadata",
     " older than the trusted or not the version the fleet's metadata names (a rollback or "
     "mix-and-match attack)"),
    (tuf_exceptions.UnsignedMetadataError, "metadata",
     " without the threshold of valid signatures"),
    (tuf_exceptions.LengthOrHashMismatchError, "a download",
     " whose length or hash differs from the signed one (tampered, mixed or endless data)"),
    (tuf_exceptions.RepositoryError, "the fleet's metadata", ""),
)


@contextmanager
def _refusals(base: str) -> Iterator[None]:
    """python-tuf's refusals and download failures as a SyncError saying which."""
    try:
        yield
    except SyncError:
        raise
    except tuf_exceptions.RepositoryError as err:
        what, why = next((w, y) for c, w, y in _REPOSITORY_REFUSALS if isinstance(err, c))
        name = f"{type(err).__name__}: " if type(err) is tuf_exceptions.RepositoryError else ""
        raise SyncError(f"refusing {what} from {base}{why}: {name}{err}") from None
    except tuf_exceptions.DownloadLengthMismatchError as err:
        raise SyncError(f"refusing a download from {base} longer than allowed (endless "
                        f"data): {err}") from None
    except tuf_exceptions.DownloadHTTPError as err:
        hint = (" (nothing published?)" if err.status_code == 404
                and "/timestamp.json:" in str(err) else "")
        raise SyncError(f"{err}{hint}") from None
    except tuf_exceptions.DownloadError as err:
        cause = err.__cause__ or err.__context__
        raise SyncError(f"{err}" + (f": {cause}" if cause else "")) from None
    except (OSError, ValueError) as err:  # python-tuf writing its metadata, bad arguments
        raise SyncError(f"sync failed: {type(err).__name__}: {err}") from None


def _utc_now() -> datetime:
    return datetime.now(UTC)


def _remove_stale_staging(models_dir: Path) -> None:
    """Remove downloads a crash or power loss interrupted (they were never current)."""
    if models_dir.is_dir():
        for p in models_dir.glob(".staging-*"):
            shutil.rmtree(p, ignore_errors=True)
        for p in models_dir.glob(".current-*"):
            p.unlink(missing_ok=True)


def _same_content(updater: Updater, models_dir: Path, version: int,
                  targets: dict[str, TargetFile]) -> None:
    """The same version number must name the same files (a re-signed expiry is fine)."""
    installed = models_dir / "versions" / str(version)
    for name, info in targets.items():
        if updater.find_cached_target(info, str(installed / name)) is None:
            raise SyncError(f"the fleet offers version {version} with other files than the "
                            f"installed version {version} ({name}): refusing it (a version "
                            "number names one content)")


def _install(models_dir: Path, staging: Path, release: dict[str, Any]) -> None:
    """Check the staged download, then make it ``versions/N`` and current."""
    version = int(release["version"])
    try:
        bundle = load_bundle(staging)
    except BundleError as err:
        raise SyncError(f"version {version} is not a loadable bundle: {err}") from None
    if bundle.version != release["model_version"]:
        raise SyncError(f"version {version}: the bundle's model_version {bundle.version!r} "
                        f"differs from the signed {release['model_version']!r}")
    for p in staging.iterdir():
        fsync_path(p)
    fsync_path(staging)
    versions = models_dir / "versions"
    versions.mkdir(exist_ok=True)
    final = versions / str(version)
    if final.exists():  # left over from an interrupted attempt (it is not current)
        shutil.rmtree(final)
    os.replace(staging, final)
    fsync_path(versions)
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
    fsync_path(models_dir)


def _child(folder: Path, name: str) -> Path:
    """``folder/name``, refusing any name that would land elsewhere or clash with ours."""
    path = folder / name
    if name in ("", ".", "..", RELEASE, TUF_DIR) or name.startswith(".") or path.name != name \
            or path.resolve().parent != folder.resolve():
        raise SyncError(f"refusing file name {name!r}: it is not a plain bundle file name")
    return path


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
                raise tuf_exceptions.DownloadHTTPError(f"GET {url}: HTTP {resp.status_code}",
                                                       resp.status_code)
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


def _is_int(x: object) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)
