"""Signed targets metadata for fleet model updates (after TUF and Uptane).

The fleet server publishes each model bundle as a numbered *version* together with a metadata
document that a vehicle verifies before it downloads anything::

    {"signed": {"_type": "raccon.targets/1", "version": 3,
                "created": "2030-01-01T00:00:00Z", "expires": "2030-01-31T00:00:00Z",
                "model_version": "1-02a5a186565a",
                "files": {"bundle.json": {"length": 1234, "sha256": "<hex>"}, ...}},
     "signatures": [{"keyid": "<sha256 hex of the raw public key>", "sig": "<base64>"}]}

The Ed25519 signature covers :func:`canonical_json` of ``signed`` (sorted keys, no spaces), so
any change to a field breaks it. What each part defends against:

* the signature, by a key the vehicle was provisioned with: a forged or altered model;
* ``length`` and ``sha256`` per file: a tampered, truncated or endless download;
* ``expires``: a *freeze attack* (a man in the middle or a stale mirror keeps serving an old,
  validly signed version so the vehicle never learns of a fix);
* ``version``, compared by the vehicle with the installed one: a *rollback* to an older,
  validly signed model (see :mod:`raccon.vehicle.sync`).

File names are plain names (no directories, no leading dot), so a vehicle never writes
outside the version's directory. This module is pure computation plus key-file I/O; HTTP
lives in the server and in :mod:`raccon.vehicle.sync`.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import os
import re
import stat
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TypeGuard

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

METADATA_TYPE = "raccon.targets/1"
DEFAULT_EXPIRY_DAYS = 30

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_UTC_ISO = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z")
_UTC_FORMAT = "%Y-%m-%dT%H:%M:%SZ"
_RESERVED = ("_type", "version", "created", "expires", "model_version", "files")


class SigningError(ValueError):
    """A key file is missing, malformed, not Ed25519, or too widely readable."""


class MetadataError(ValueError):
    """Metadata was refused: malformed, badly signed or expired."""


class SignatureError(MetadataError):
    """The metadata carries no valid signature by the trusted key."""


class ExpiredError(MetadataError):
    """The metadata has expired (a freeze attack or a stale server)."""


# --- keys -------------------------------------------------------------------------------------

def generate_keypair(out_dir: Path) -> tuple[Path, Path]:
    """Write a new Ed25519 key pair: ``signing.key`` (PKCS8 PEM, mode 0600) and ``signing.pub``.

    The private key file is created with ``O_EXCL`` and mode 0600, so it is never readable by
    others, not even briefly, and an existing key is never overwritten. ``out_dir`` is created
    with mode 0700 if missing. Returns ``(key path, public key path)``.
    """
    out_dir = Path(out_dir)
    key_path, pub_path = out_dir / "signing.key", out_dir / "signing.pub"
    if key_path.exists():
        raise SigningError(f"{key_path} already exists; refusing to overwrite a signing key")
    out_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    private_key = Ed25519PrivateKey.generate()
    pem = private_key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
    try:
        fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningError(f"{key_path} already exists; refusing to overwrite a signing key"
                           ) from None
    with os.fdopen(fd, "wb") as f:
        f.write(pem)
        f.flush()
        os.fsync(f.fileno())
    pub_path.write_bytes(private_key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return key_path, pub_path


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """Load an unencrypted Ed25519 PKCS8 PEM key; refuse it if group or others may access it."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as err:
        raise SigningError(f"cannot read private key {path}: {err.strerror or err}") from None
    if mode & 0o077:
        raise SigningError(f"private key {path} has mode {stat.S_IMODE(mode):04o}, which gives "
                           f"access to group/other; run: chmod 600 {path}")
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as err:
        raise SigningError(f"{path} is not an unencrypted PEM private key: {err}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningError(f"{path} holds a {type(key).__name__}, not an Ed25519 private key")
    return key


def load_public_key(path: Path) -> Ed25519PublicKey:
    """Load an Ed25519 public key (SubjectPublicKeyInfo PEM)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise SigningError(f"cannot read public key {path}: {err.strerror or err}") from None
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError) as err:
        raise SigningError(f"{path} is not a PEM public key: {err}") from None
    if not isinstance(key, Ed25519PublicKey):
        raise SigningError(f"{path} holds a {type(key).__name__}, not an Ed25519 public key")
    return key


def key_id(public_key: Ed25519PublicKey) -> str:
    """SHA-256 (hex) of the raw 32-byte public key: how signatures name their key."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()


# --- building blocks --------------------------------------------------------------------------

def canonical_json(obj: Any) -> bytes:
    """The bytes that are signed: sorted keys, no whitespace, UTF-8, no NaN/inf."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False).encode()


def file_info(path: Path) -> dict[str, Any]:
    """``{"length": bytes, "sha256": hex}`` of a file, read in 1 MiB chunks."""
    h, n = hashlib.sha256(), 0
    with Path(path).open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
            n += len(chunk)
    return {"length": n, "sha256": h.hexdigest()}


def utc_iso(t: datetime) -> str:
    """``YYYY-MM-DDTHH:MM:SSZ`` of an aware datetime (converted to UTC, seconds truncated)."""
    if t.tzinfo is None or t.utcoffset() is None:
        raise ValueError(f"need a timezone-aware datetime, got naive {t!r}")
    return t.astimezone(UTC).strftime(_UTC_FORMAT)


def parse_utc(s: str) -> datetime:
    """Inverse of :func:`utc_iso`; :class:`MetadataError` on anything else."""
    if not isinstance(s, str) or not _UTC_ISO.fullmatch(s):
        raise MetadataError(f"bad timestamp {s!r}: expected YYYY-MM-DDTHH:MM:SSZ")
    try:
        return datetime.strptime(s, _UTC_FORMAT).replace(tzinfo=UTC)
    except ValueError as err:
        raise MetadataError(f"bad timestamp {s!r}: {err}") from None


def sign_metadata(signed: dict[str, Any], private_key: Ed25519PrivateKey) -> dict[str, Any]:
    """Wrap ``signed`` with one Ed25519 signature over its canonical JSON."""
    sig = private_key.sign(canonical_json(signed))
    return {"signed": signed,
            "signatures": [{"keyid": key_id(private_key.public_key()),
                            "sig": base64.b64encode(sig).decode("ascii")}]}


def build_targets(version: int, files: dict[str, Path], *, model_version: str,
                  created: datetime, expires: datetime,
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``signed`` part for one published version (hashing each file in ``files``).

    ``files`` maps the published file name to its path on disk. ``extra`` adds fields (they may
    not replace the standard ones).
    """
    if not _is_int(version) or version < 1:
        raise ValueError(f"version must be an integer >= 1, got {version!r}")
    if expires <= created:
        raise ValueError(f"expires ({expires}) must be after created ({created})")
    if not files:
        raise ValueError("a published version needs at least one file")
    for name in files:
        _check_name(name, ValueError)
    clash = sorted(set(extra or {}) & set(_RESERVED))
    if clash:
        raise ValueError(f"extra fields may not replace standard fields {clash}")
    return {"_type": METADATA_TYPE, "version": version, "created": utc_iso(created),
            "expires": utc_iso(expires), "model_version": model_version,
            "files": {name: file_info(p) for name, p in sorted(files.items())}, **(extra or {})}


# --- verification -----------------------------------------------------------------------------

def verify_metadata(doc: Any, trusted_key: Ed25519PublicKey, now: datetime) -> dict[str, Any]:
    """Check a metadata document's structure, signature and expiry; return its ``signed`` part.

    The order is: strict structure (:class:`MetadataError`), a valid signature by
    ``trusted_key`` (:class:`SignatureError`), then ``now < expires`` (:class:`ExpiredError`).
    ``now`` must be timezone-aware. Rollback is the caller's check (it knows what is installed).
    """
    if now.tzinfo is None or now.utcoffset() is None:
        raise ValueError("now must be a timezone-aware datetime")
    if not isinstance(doc, dict) or not isinstance(doc.get("signed"), dict) \
            or not isinstance(doc.get("signatures"), list):
        raise MetadataError("metadata must be an object with a 'signed' object and a "
                            "'signatures' list")
    signed: dict[str, Any] = doc["signed"]
    if signed.get("_type") != METADATA_TYPE:
        raise MetadataError(f"metadata _type is {signed.get('_type')!r}, expected "
                            f"{METADATA_TYPE!r}")
    version = signed.get("version")
    if not _is_int(version) or version < 1:
        raise MetadataError(f"metadata version must be an integer >= 1, got {version!r}")
    for field in ("created", "expires"):
        if field not in signed:
            raise MetadataError(f"metadata of version {version} lacks {field!r}")
    created, expires = parse_utc(signed["created"]), parse_utc(signed["expires"])
    if expires <= created:
        raise MetadataError(f"metadata of version {version} expires ({signed['expires']}) "
                            f"before it was created ({signed['created']})")
    if not isinstance(signed.get("model_version"), str) or not signed["model_version"]:
        raise MetadataError(f"metadata of version {version}: model_version must be a non-empty "
                            f"string, got {signed.get('model_version')!r}")
    files = signed.get("files")
    if not isinstance(files, dict) or not files:
        raise MetadataError(f"metadata of version {version}: 'files' must be a non-empty object")
    for name, info in files.items():
        _check_name(name, MetadataError)
        if not isinstance(info, dict) or not _is_int(info.get("length")) \
                or info["length"] < 0:
            raise MetadataError(f"metadata file {name!r}: 'length' must be an integer >= 0")
        if not isinstance(info.get("sha256"), str) or not _SHA256_HEX.fullmatch(info["sha256"]):
            raise MetadataError(f"metadata file {name!r}: 'sha256' must be 64 lowercase hex "
                                f"digits")
    try:
        message = canonical_json(signed)
    except (ValueError, TypeError) as err:
        raise MetadataError(f"metadata of version {version} is not canonical JSON: {err}"
                            ) from None

    trusted_id = key_id(trusted_key)
    mine = [s for s in doc["signatures"] if isinstance(s, dict) and s.get("keyid") == trusted_id]
    if not mine:
        raise SignatureError(f"metadata is not signed by the trusted key {trusted_id[:12]}")
    for s in mine:
        try:
            trusted_key.verify(base64.b64decode(str(s.get("sig")), validate=True), message)
            break
        except (InvalidSignature, binascii.Error, ValueError):
            continue
    else:
        raise SignatureError(f"bad signature by the trusted key {trusted_id[:12]} on metadata of "
                             f"version {version}: it was altered or the signature is corrupt")

    if now >= expires:
        raise ExpiredError(f"metadata of version {version} expired at {signed['expires']}; "
                           f"refusing it (freeze attack or stale server)")
    return signed


def _is_int(x: object) -> TypeGuard[int]:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_name(name: Any, error: type[ValueError]) -> None:
    """A published file name is a plain name: it cannot address anything outside its folder."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or ".." in name \
            or name.startswith(".") or "\x00" in name:
        raise error(f"bad file name {name!r}: must be a plain name (no '/', '\\', '..', "
                    f"leading '.')")
