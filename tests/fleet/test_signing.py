"""Key files, canonical signing and the strict checks of the migration handover."""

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
    HANDOVER_TYPE,
    ExpiredError,
    MetadataError,
    SignatureError,
    SigningError,
    build_handover,
    canonical_json,
    file_info,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    parse_utc,
    sign_metadata,
    utc_iso,
    verify_handover,
)

CREATED = datetime(2030, 1, 1, tzinfo=UTC)
EXPIRES = CREATED + timedelta(days=30)
NOW = CREATED + timedelta(hours=1)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


@pytest.fixture(scope="module")
def key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.from_private_bytes(bytes(range(32)))


ROOT = b'{"signed": {"_type": "root", "version": 1}}'


@pytest.fixture
def doc(key: Ed25519PrivateKey) -> dict[str, Any]:
    return sign_metadata(build_handover(ROOT, 1, created=CREATED, expires=EXPIRES), key)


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
    assert generate_keypair(out, "root-1") == (out / "root-1.key", out / "root-1.pub")
    for bad in ("../x", "a/b", ".hidden", ""):
        with pytest.raises(SigningError, match="bad file name"):
            generate_keypair(out, bad)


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


def test_build_handover_fields_and_refusals() -> None:
    import hashlib
    signed = build_handover(ROOT, 1, created=CREATED, expires=EXPIRES)
    assert signed == {"_type": HANDOVER_TYPE, "version": 1, "created": "2030-01-01T00:00:00Z",
                      "expires": "2030-01-31T00:00:00Z",
                      "root": {"version": 1, "length": len(ROOT),
                               "sha256": hashlib.sha256(ROOT).hexdigest()}}
    with pytest.raises(ValueError, match="after created"):
        build_handover(ROOT, 1, created=CREATED, expires=CREATED)


def test_sign_verify_round_trip(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    assert doc["signatures"][0]["keyid"] == key_id(key.public_key())
    assert verify_handover(doc, key.public_key(), NOW) == doc["signed"]["root"]


@pytest.mark.parametrize("field, value", [
    ("version", 4), ("expires", "2099-01-01T00:00:00Z"),
    ("root", {"version": 1, "length": 1, "sha256": "0" * 64}),
])
def test_tampered_signed_field_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey,
                                          field: str, value: Any) -> None:
    doc["signed"][field] = value
    with pytest.raises(SignatureError, match="bad signature"):
        verify_handover(doc, key.public_key(), NOW)


def test_corrupt_signature_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    doc["signatures"][0]["sig"] = "!!not base64!!"
    with pytest.raises(SignatureError, match="bad signature"):
        verify_handover(doc, key.public_key(), NOW)


def test_other_key_is_refused(doc: dict[str, Any]) -> None:
    other = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33))).public_key()
    with pytest.raises(SignatureError, match=f"not signed by the trusted key {key_id(other)[:12]}"):
        verify_handover(doc, other, NOW)


def test_signature_by_other_key_with_trusted_keyid_is_refused(
        doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    other = Ed25519PrivateKey.from_private_bytes(bytes(range(1, 33)))
    forged = sign_metadata(doc["signed"], other)
    forged["signatures"][0]["keyid"] = key_id(key.public_key())
    with pytest.raises(SignatureError, match="bad signature"):
        verify_handover(forged, key.public_key(), NOW)


def test_expired_metadata_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    assert verify_handover(doc, key.public_key(), EXPIRES - timedelta(seconds=1))
    for now in (EXPIRES, EXPIRES + timedelta(days=1)):
        with pytest.raises(ExpiredError, match="expired at 2030-01-31T00:00:00Z"):
            verify_handover(doc, key.public_key(), now)


def _drop(d: dict[str, Any], k: str) -> None:
    del d[k]


@pytest.mark.parametrize("mutate, message", [
    (lambda s: s.update(_type="raccon.targets/1"), "_type"),
    (lambda s: _drop(s, "expires"), "lacks 'expires'"),
    (lambda s: s.update(created="yesterday"), "bad timestamp"),
    (lambda s: s.update(expires=s["created"]), "before it was created"),
    (lambda s: _drop(s, "root"), "'root' must hold"),
    (lambda s: s.update(root=["x"]), "'root' must hold"),
    (lambda s: s["root"].update(version=0), "'root' must hold"),
    (lambda s: s["root"].update(version=True), "'root' must hold"),
    (lambda s: s["root"].update(length=0), "'root' must hold"),
    (lambda s: s["root"].update(length="10"), "'root' must hold"),
    (lambda s: s["root"].update(sha256="AB" * 32), "'root' must hold"),
    (lambda s: s["root"].update(sha256="ab"), "'root' must hold"),
    (lambda s: s.update(extra=float("nan")), "canonical JSON"),
])
def test_malformed_signed_part_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey,
                                          mutate: Any, message: str) -> None:
    bad = copy.deepcopy(doc)
    mutate(bad["signed"])
    if message != "canonical JSON":  # re-signed, so only the structure check can refuse it
        bad = sign_metadata(bad["signed"], key)
    with pytest.raises(MetadataError, match=message) as info:
        verify_handover(bad, key.public_key(), NOW)
    assert not isinstance(info.value, SignatureError | ExpiredError)


@pytest.mark.parametrize("bad", [None, [], "x", {"signed": {}}, {"signatures": []},
                                 {"signed": [], "signatures": []},
                                 {"signed": {}, "signatures": {}}])
def test_malformed_envelope_is_refused(bad: Any, key: Ed25519PrivateKey) -> None:
    with pytest.raises(MetadataError, match="'signed' object and a 'signatures' list"):
        verify_handover(bad, key.public_key(), NOW)


def test_unsigned_metadata_is_refused(doc: dict[str, Any], key: Ed25519PrivateKey) -> None:
    doc["signatures"] = []
    with pytest.raises(SignatureError, match="not signed by the trusted key"):
        verify_handover(doc, key.public_key(), NOW)
