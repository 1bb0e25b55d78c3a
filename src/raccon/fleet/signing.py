"""Ed25519 key files, and the one document the fleet's first signing scheme still signs.

Model updates are secured with The Update Framework (:mod:`raccon.fleet.tuf_repo`, python-tuf).
This module keeps what is ours around it:

* key files: :func:`generate_keypair` writes ``NAME.key`` (PKCS8 PEM, mode 0600, never
  overwritten) and ``NAME.pub``; :func:`load_private_key` refuses a key others may read. Every
  TUF role's keys are such files.
* the *handover* (migration from the fleet's earlier format, where one Ed25519 key signed
  every model version): the old key signs the hash and length of the first TUF root, so a
  vehicle provisioned with only that key's ``signing.pub`` can take the root as its trust
  anchor without being provisioned again::

    {"signed": {"_type": "raccon.tuf-handover/1", "version": 1,
                "created": "2030-01-01T00:00:00Z", "expires": "2031-01-01T00:00:00Z",
                "root": {"version": 1, "length": 1234, "sha256": "<hex>"}},
     "signatures": [{"keyid": "<sha256 hex of the raw public key>", "sig": "<base64>"}]}

  The Ed25519 signature covers :func:`canonical_json` of ``signed`` (sorted keys, no spaces).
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

HANDOVER_TYPE = "raccon.tuf-handover/1"

_SHA256_HEX = re.compile(r"[0-9a-f]{64}")
_UTC_ISO = re.compile(r"\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}Z")
_UTC_FORMAT = "%Y-%m-%dT%H:%M:%SZ"


class SigningError(ValueError):
    """A key file is missing, malformed, not Ed25519, or too widely readable."""


class MetadataError(ValueError):
    """Metadata was refused: malformed, badly signed or expired."""


class SignatureError(MetadataError):
    """The metadata carries no valid signature by the trusted key."""


class ExpiredError(MetadataError):
    """The metadata has expired (a freeze attack or a stale server)."""


# --- keys -------------------------------------------------------------------------------------

def generate_keypair(out_dir: Path, name: str = "signing") -> tuple[Path, Path]:
    """Write a new Ed25519 key pair: ``NAME.key`` (PKCS8 PEM, mode 0600) and ``NAME.pub``.

    The private key file is created with ``O_EXCL`` and mode 0600, so it is never readable by
    others, not even briefly, and an existing key is never overwritten. ``out_dir`` is created
    with mode 0700 if missing. Returns ``(key path, public key path)``.
    """
    _check_name(name, SigningError)
    out_dir = Path(out_dir)
    key_path, pub_path = out_dir / f"{name}.key", out_dir / f"{name}.pub"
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
    with pub_path.open("wb") as f:
        f.write(private_key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
        f.flush()
        os.fsync(f.fileno())
    dir_fd = os.open(out_dir, os.O_RDONLY)  # the two new names survive a power loss
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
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


def build_handover(root_bytes: bytes, root_version: int, *, created: datetime,
                   expires: datetime) -> dict[str, Any]:
    """The ``signed`` part of a handover naming one root metadata file (see the docstring)."""
    if expires <= created:
        raise ValueError(f"expires ({expires}) must be after created ({created})")
    return {"_type": HANDOVER_TYPE, "version": 1, "created": utc_iso(created),
            "expires": utc_iso(expires),
            "root": {"version": int(root_version), "length": len(root_bytes),
                     "sha256": hashlib.sha256(root_bytes).hexdigest()}}


def verify_handover(doc: Any, trusted_key: Ed25519PublicKey, now: datetime) -> dict[str, Any]:
    """Check a handover's structure, signature and expiry; return its ``root`` entry.

    The order is: strict structure (:class:`MetadataError`), a valid signature by
    ``trusted_key`` (:class:`SignatureError`), then ``now < expires`` (:class:`ExpiredError`).
    ``now`` must be timezone-aware.
    """
    if now.tzinfo is None or now.utcoffset() is None:
        raise ValueError("now must be a timezone-aware datetime")
    if not isinstance(doc, dict) or not isinstance(doc.get("signed"), dict) \
            or not isinstance(doc.get("signatures"), list):
        raise MetadataError("the handover must be an object with a 'signed' object and a "
                            "'signatures' list")
    signed: dict[str, Any] = doc["signed"]
    if signed.get("_type") != HANDOVER_TYPE:
        raise MetadataError(f"handover _type is {signed.get('_type')!r}, expected "
                            f"{HANDOVER_TYPE!r}")
    for field in ("created", "expires"):
        if field not in signed:
            raise MetadataError(f"the handover lacks {field!r}")
    created, expires = parse_utc(signed["created"]), parse_utc(signed["expires"])
    if expires <= created:
        raise MetadataError(f"the handover expires ({signed['expires']}) before it was "
                            f"created ({signed['created']})")
    root = signed.get("root")
    if not isinstance(root, dict) or not _is_int(root.get("version")) or root["version"] < 1 \
            or not _is_int(root.get("length")) or root["length"] < 1 \
            or not isinstance(root.get("sha256"), str) \
            or not _SHA256_HEX.fullmatch(root["sha256"]):
        raise MetadataError("the handover's 'root' must hold a version >= 1, a length >= 1 and "
                            "a sha256 of 64 lowercase hex digits")
    try:
        message = canonical_json(signed)
    except (ValueError, TypeError) as err:
        raise MetadataError(f"the handover is not canonical JSON: {err}") from None

    trusted_id = key_id(trusted_key)
    mine = [s for s in doc["signatures"] if isinstance(s, dict) and s.get("keyid") == trusted_id]
    if not mine:
        raise SignatureError(f"the handover is not signed by the trusted key {trusted_id[:12]}")
    for s in mine:
        try:
            trusted_key.verify(base64.b64decode(str(s.get("sig")), validate=True), message)
            break
        except (InvalidSignature, binascii.Error, ValueError):
            continue
    else:
        raise SignatureError(f"bad signature by the trusted key {trusted_id[:12]} on the "
                             "handover: it was altered or the signature is corrupt")
    if now >= expires:
        raise ExpiredError(f"the handover expired at {signed['expires']}; refusing it")
    return dict(root)


def _is_int(x: object) -> TypeGuard[int]:
    return isinstance(x, int) and not isinstance(x, bool)


def _check_name(name: Any, error: type[ValueError]) -> None:
    """A published file name is a plain name: it cannot address anything outside its folder."""
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or ".." in name \
            or name.startswith(".") or "\x00" in name:
        raise error(f"bad file name {name!r}: must be a plain name (no '/', '\\', '..', "
                    f"leading '.')")
