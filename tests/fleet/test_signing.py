"""Keys, canonical signing and the strict checks of verify_metadata."""

from __future__ import annotations

import copy
import os
import stat
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from raccon.fleet.signing import (
    METADATA_TYPE,
    ExpiredError,
    MetadataError,
    SignatureError,
    SigningError,
    build_targets,
    canonical_json,
    file_info,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    parse_utc,
    sign_metadata,
    utc_iso,
    verify_metadata,
)

CREATED = datetime(2030, 1, 1, tzinfo=UTC)
EXPIRES = CREATED + timedelta(days=30)
NOW = CREATED + timedelta(hours=1)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture(scope="module")
def key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.from_private_bytes(bytes(range(32)))


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    (tmp_path / "bundle.json").write_text('{"a": 1}')
    (tmp_path / "weights.npz").write_bytes(bytes(range(256)) * 4)
    return {"bundle.json": tmp_path / "bundle.json", "weights.npz": tmp_path / "weights.npz"}


@pytest.fixture
def doc(files: dict[str, Path], key: Ed25519PrivateKey) -> dict[str, Any]:
    signed = build_targets(3, files, model_version="1-abc", created=CREATED, expires=EXPIRES)
    return sign_metadata(signed, key)


def test_generate_keypair_modes_and_no_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "keys"
    key_path, pub_path = generate_keypair(out)
    assert (key_path, pub_path) == (out / "signing.key", out / "signing.pub")
    assert _mode(key_path) == 0o600
    assert _mode(out) == 0o700
    assert b"BEGIN PRIVATE KEY" in key_path.read_bytes()
    assert b"BEGIN PUBLIC KEY" in pub_path.read_bytes()
    private, public = load_private_key(key_path), load_public_key(pub_path)
    assert key_id(private.public_key()) == key_id(public)
    before = key_path.read_bytes()
    with pytest.raises(SigningError, match="refusing to overwrite"):
        generate_keypair(out)
    assert key_path.read_bytes() == before


def test_load_private_key_refuses_group_or_world_access(tmp_path: Path) -> None:
    key_path, _ = generate_keypair(tmp_path / "k")
    os.chmod(key_path, 0o644)
    with pytest.raises(SigningError, match="0644.*chmod 600"):
        load_private_key(key_path)
    os.chmod(key_path, 0o640)
    with pytest.raises(SigningError, match="group/other"):
        load_private_key(key_path)


def test_load_keys_refuse_missing_garbage_and_other_algorithms(tmp_path: Path) -> None:
    missing = tmp_path / "nope.key"
    with pytest.raises(SigningError, match="nope.key"):
        load_private_key(missing)
    with pytest.raises(SigningError, match="nope.key"):
        load_public_key(missing)
    garbage = tmp_path / "garbage.pem"
    garbage.write_bytes(b"not a key")
    os.chmod(garbage, 0o600)
    with pytest.raises(SigningError, match="garbage.pem"):
        load_private_key(garbage)
    with pytest.raises(SigningError, match="garbage.pem"):
        load_public_key(garbage)
    ec_key = ec.generate_private_key(ec.SECP256R1())
    ec_priv, ec_pub = tmp_path / "ec.key", tmp_path / "ec.pub"
    ec_priv.write_bytes(ec_key.private_bytes(serialization.Encoding.PEM,
                                             serialization.PrivateFormat.PKCS8,
                                             serialization.NoEncryption()))
    os.chmod(ec_priv, 0o600)
    ec_pub.write_bytes(ec_key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    with pytest.raises(SigningError, match="not an Ed25519"):
        load_private_key(ec_priv)
    with pytest.raises(SigningError, match="not an Ed25519"):
        load_public_key(ec_pub)


def test_key_id_is_sha256_of_raw_public_key(key: Ed25519PrivateKey) -> None:
    import hashlib
    raw = key.public_key().public_bytes(serialization.Encoding.Raw,
                                        serialization.PublicFormat.Raw)
    assert key_id(key.public_key()) == hashlib.sha256(raw).hexdigest()


def test_canonical_json_and_file_info(tmp_path: Path) -> None:
    assert canonical_json({"b": 1, "a": ["é", 2.5]}) == '{"a":["é",2.5],"b":1}'.encode()
    with pytest.raises(ValueError):
        canonical_json({"x": float("nan")})
    p = tmp_path / "f"
    p.write_bytes(b"abc")
    assert file_info(p) == {"length": 3, "sha256": "ba7816bf8f01cfea414140de5dae2223b00361a3"
                                                   "96177a9cb410ff61f20015ad"}


def test_utc_iso_round_trip() -> None:
    t = datetime(2030, 5, 6, 7, 8, 9, 123456, tzinfo=UTC)
    assert utc_iso(t) == "2030-05-06T07:08:09Z"
    assert parse_utc("2030-05-06T07:08:09Z") == t.replace(microsecond=0)
    assert utc_iso(datetime(2030, 1, 1, 2, tzinfo=timezone(timedelta(hours=2)))) \
        == "2030-01-01T00:00:00Z"
    with pytest.raises(ValueError, match="naive"):
        utc_iso(datetime(2030, 1, 1))
    for bad in ("2030-01-01 00:00:00", "2030-01-01T00:00:00+00:00", "2030-13-01T00:00:00Z", 5):
        with pytest.raises(MetadataError, match="bad timestamp"):
            parse_utc(bad)  # type: ignore[arg-type]


def test_build_targets_fields_and_refusals(files: dict[str, Path]) -> None:
    signed = build_targets(1, files, model_version="m", created=CREATED, expires=EXPIRES,
                           extra={"notes": "x"})
    assert signed == {"_type": METADATA_TYPE, "version": 1, "created": "2030-01-01T00:00:00Z",
                      "expires": "2030-01-31T00:00:00Z", "model_version": "m", "notes": "x",
                      "files": {n: file_info(p) for n, p in files.items()}}
    for version in (0, True, "1"):
        with pytest.raises(ValueError, match="version"):
            build_targets(version, files, model_version="m", created=CREATED,  # type: ignore[arg-type]
                          expires=EXPIRES)
    with pytest.raises(ValueError, match="after created"):
        build_targets(1, files, model_version="m", created=CREATED, expires=CREATED)
    with pytest.raises(ValueError, match="replace standard"):
        build_targets(1, files, model_version="m", created=CREATED, expires=EXPIRES,
                      extra={"version": 9})


def test_sign_verify_round_trip(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    assert doc["signatures"][0]["keyid"] == key_id(key.public_key())
    signed = verify_metadata(doc, key.public_key(), NOW)
    assert signed == doc["signed"]
    assert signed["version"] == 3 and set(signed["files"]) == {"bundle.json", "weights.npz"}


@pytest.mark.parametrize("field, value", [
    ("version", 4), ("model_version", "1-evil"), ("expires", "2099-01-01T00:00:00Z"),
    ("files", {"weights.npz": {"length": 1, "sha256": "0" * 64}}),
])
def test_tampered_signed_field_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey,
                                          field: str, value: Any) -> None:
    doc["signed"][field] = value
    with pytest.raises(SignatureError, match="bad signature"):
        verify_metadata(doc, key.public_key(), NOW)


def test_corrupt_signature_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    doc["signatures"][0]["sig"] = "!!not base64!!"
    with pytest.raises(SignatureError, match="bad signature"):
        verify_metadata(doc, key.public_key(), NOW)


def test_other_key_is_refused(doc: dict[str, Any]) -> None:
    other = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33))).public_key()
    with pytest.raises(SignatureError, match=f"not signed by the trusted key {key_id(other)[:12]}"):
        verify_metadata(doc, other, NOW)


def test_signature_by_other_key_with_trusted_keyid_is_refused(
        doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    other = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))
    forged = sign_metadata(doc["signed"], other)
    forged["signatures"][0]["keyid"] = key_id(key.public_key())
    with pytest.raises(SignatureError, match="bad signature"):
        verify_metadata(forged, key.public_key(), NOW)


def test_expired_metadata_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    assert verify_metadata(doc, key.public_key(), EXPIRES - timedelta(seconds=1))
    for now in (EXPIRES, EXPIRES + timedelta(days=1)):
        with pytest.raises(ExpiredError, match="version 3 expired at 2030-01-31T00:00:00Z.*"
                                               "freeze attack"):
            verify_metadata(doc, key.public_key(), now)


def _drop(d: dict[str, Any], k: str) -> None:
    del d[k]


@pytest.mark.parametrize("mutate, message", [
    (lambda s: _drop(s, "version"), "version must be an integer"),
    (lambda s: s.update(version=True), "version must be an integer"),
    (lambda s: s.update(version="3"), "version must be an integer"),
    (lambda s: s.update(version=0), "version must be an integer"),
    (lambda s: s.update(_type="tuf.targets"), "_type"),
    (lambda s: _drop(s, "expires"), "lacks 'expires'"),
    (lambda s: s.update(created="yesterday"), "bad timestamp"),
    (lambda s: s.update(expires=s["created"]), "before it was created"),
    (lambda s: _drop(s, "model_version"), "model_version"),
    (lambda s: s.update(files={}), "non-empty"),
    (lambda s: s.update(files=["bundle.json"]), "non-empty"),
    (lambda s: s["files"].update({"../x": s["files"]["bundle.json"]}), "bad file name '../x'"),
    (lambda s: s["files"].update({"a/b": s["files"]["bundle.json"]}), "bad file name"),
    (lambda s: s["files"].update({"a\\b": s["files"]["bundle.json"]}), "bad file name"),
    (lambda s: s["files"].update({".hidden": s["files"]["bundle.json"]}), "bad file name"),
    (lambda s: s["files"].update({"..": s["files"]["bundle.json"]}), "bad file name"),
    (lambda s: s["files"]["weights.npz"].update(length=-1), "'length'"),
    (lambda s: s["files"]["weights.npz"].update(length=False), "'length'"),
    (lambda s: s["files"]["weights.npz"].update(length="10"), "'length'"),
    (lambda s: s["files"]["weights.npz"].update(sha256="AB" * 32), "'sha256'"),
    (lambda s: s["files"]["weights.npz"].update(sha256="ab"), "'sha256'"),
    (lambda s: s.update(extra=float("nan")), "canonical JSON"),
])
def test_malformed_signed_part_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey,
                                          mutate: Any, message: str) -> None:
    bad = copy.deepcopy(doc)
    mutate(bad["signed"])
    if message != "canonical JSON":  # re-signed, so only the structure check can refuse it
        bad = sign_metadata(bad["signed"], key)
    with pytest.raises(MetadataError, match=message) as info:
        verify_metadata(bad, key.public_key(), NOW)
    assert not isinstance(info.value, SignatureError | ExpiredError)


@pytest.mark.parametrize("bad", [None, [], "x", {"signed": {}}, {"signatures": []},
                                 {"signed": [], "signatures": []},
                                 {"signed": {}, "signatures": {}}])
def test_malformed_envelope_is_refused(bad: Any, key: Ed25519PrivateKey) -> None:
    with pytest.raises(MetadataError, match="'signed' object and a 'signatures' list"):
        verify_metadata(bad, key.public_key(), NOW)


def test_unsigned_metadata_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    doc["signatures"] = []
    with pytest.raises(SignatureError, match="not signed by the trusted key"):
        verify_metadata(doc, key.public_key(), NOW)
