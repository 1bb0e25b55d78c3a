"""The upload service under a hostile vehicle, each attack through a real server on loopback:
a decompression bomb, stalled uploads, quotas, padded file metadata, request smuggling's
framing, a 300-digit version, a client that goes away, and what a revoked vehicle leaves."""

from __future__ import annotations

import io
import json
import socket
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pyarrow.parquet as pq
import pytest

from raccon.fleet.local import LocalServer, synthetic_batch
from raccon.fleet.service import Fleet
from raccon.fleet.validate import BatchInvalid, IsolatedValidator, validate_batch
from tests.fleet.hostile import decompression_bomb


def _vm(pid: int, field: str = "VmHWM") -> int:
    """A process's ``/proc`` memory figure, in bytes."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise AssertionError(field)


def _tokens(store: Path, *vehicles: str) -> dict[str, str]:
    fleet = Fleet(None, store)
    try:
        return {v: fleet.db.add_principal(v) for v in vehicles}
    finally:
        fleet.close()


def _put(url: str, token: str, vehicle: str, batch: tuple[str, bytes],
         timeout: float = 60.0) -> httpx.Response:
    bid, data = batch
    return httpx.put(f"{url}/v1/vehicles/{vehicle}/batches/{bid}", content=data,
                     headers={"Authorization": f"Bearer {token}"}, timeout=timeout)


@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[LocalServer, dict[str, str]]]:
    store = tmp_path / "store"
    tokens = _tokens(store, "car-1", "car-2", "car-3")
    with LocalServer(store, extra_args=("--body-timeout-s", "3", "--quota-batches", "4",
                                        "--max-uploads-per-vehicle", "2")) as server:
        yield server, tokens


def test_a_decompression_bomb_is_refused_and_the_server_keeps_its_memory(
        served: tuple[LocalServer, dict[str, str]]) -> None:
    """1 MB that decompresses to 1 GiB (its footer lying about it, so that a check of the
    footer alone passes): refused, not stored, and the server's memory does not grow; an
    honest batch is stored right after."""
    server, tokens = served
    bid, bomb = decompression_bomb("car-1", 1 << 30, lie=True)
    assert len(bomb) < 1_200_000
    assert server.proc is not None
    before = _vm(server.proc.pid)
    r = _put(server.url, tokens["car-1"], "car-1", (bid, bomb))
    assert r.status_code == 422 and r.json()["refused"] is True
    assert "decompression bomb" in r.json()["detail"]
    assert _vm(server.proc.pid) - before < 64 << 20  # it never held the gigabyte
    ok = _put(server.url, tokens["car-1"], "car-1", synthetic_batch("car-1", rows=600))
    assert ok.status_code == 201
    listed = httpx.get(f"{server.url}/healthz").json()
    assert listed["status"] == "ok"


def test_the_capped_decoder_refuses_a_bomb_the_uncapped_one_would_decode() -> None:
    """The same bomb (256 MiB, honest footer) in this process is merely malformed after it
    was decompressed; in a capped worker it cannot be decompressed at all."""
    import resource

    bid, bomb = decompression_bomb("car-1", 256 << 20)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss << 10
    with pytest.raises(BatchInvalid, match="unreadable Parquet file: .*levels"):
        validate_batch(bomb, "car-1", bid)
    # 256 MiB were allocated for that answer (the peak grows unless it was higher before)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss << 10
    assert after - before > 200 << 20 or before > 400 << 20
    capped = IsolatedValidator(workers=1, decode_bytes=64 << 20)
    try:
        with pytest.raises(BatchInvalid, match="decompression bomb.*malloc of size 268435456"):
            capped(bomb, "car-1", bid)
        honest_id, honest = synthetic_batch("car-1", rows=90_000)  # the largest batch
        assert capped(honest, "car-1", honest_id).rows == 90_000
    finally:
        capped.close()


def _stall(url: str, token: str, vehicle: str, length: int = 100_000) -> socket.socket:
    """A PUT whose headers arrive and whose body never does."""
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)))
    bid = synthetic_batch(vehicle, rows=100)[0]
    s.sendall(f"PUT /v1/vehicles/{vehicle}/batches/{bid} HTTP/1.1\r\nHost: x\r\n"
              f"Authorization: Bearer {token}\r\nContent-Length: {length}\r\n\r\n".encode())
    return s


def test_stalled_uploads_hold_no_slot_for_long_and_never_block_other_vehicles(
        tmp_path: Path) -> None:
    store = tmp_path / "store"
    tokens = _tokens(store, "car-1", "car-2")
    with LocalServer(store, extra_args=("--body-timeout-s", "6")) as server:
        stalled = [_stall(server.url, tokens["car-1"], "car-1") for _ in range(16)]
        try:
            time.sleep(0.5)
            third = _put(server.url, tokens["car-1"], "car-1", synthetic_batch("car-1"))
            assert third.status_code == 429 and "in flight" in third.json()["detail"]
            t0 = time.monotonic()
            r = _put(server.url, tokens["car-2"], "car-2", synthetic_batch("car-2"),
                     timeout=20)
            assert r.status_code == 201 and time.monotonic() - t0 < 5.0  # not held up
            answers = []
            for sock in stalled:  # the two that got in are cut off at --body-timeout-s 6
                sock.settimeout(15)
                try:
                    answers.append(sock.recv(200).split(b"\r\n")[0])
                except (TimeoutError, ConnectionError):
                    answers.append(b"")
            assert sum(b" 408 " in a for a in answers) == 2
            assert sum(b" 429 " in a for a in answers) == 14
        finally:
            for sock in stalled:
                sock.close()
        again = _put(server.url, tokens["car-1"], "car-1", synthetic_batch("car-1"))
        assert again.status_code == 201  # its slots were given back


def test_a_vehicle_over_its_hourly_quota_is_told_when_to_come_back(
        served: tuple[LocalServer, dict[str, str]]) -> None:
    server, tokens = served
    for i in range(4):
        assert _put(server.url, tokens["car-3"], "car-3",
                    synthetic_batch("car-3", rows=200, seed=i)).status_code == 201
    r = _put(server.url, tokens["car-3"], "car-3", synthetic_batch("car-3", rows=200, seed=9))
    assert r.status_code == 429 and "quota 4" in r.json()["detail"]
    assert 3500 <= int(r.headers["Retry-After"]) <= 3600
    # the others are not counted against it
    assert _put(server.url, tokens["car-2"], "car-2", synthetic_batch("car-2")).status_code == 201


def test_the_byte_quota_counts_what_is_stored(tmp_path: Path) -> None:
    store = tmp_path / "store"
    tokens = _tokens(store, "car-1")
    with LocalServer(store, extra_args=("--quota-mb", "0.5")) as server:
        batch = synthetic_batch("car-1", rows=2000)
        assert len(batch[1]) < 0.5 * (1 << 20)
        codes = [_put(server.url, tokens["car-1"], "car-1",
                      synthetic_batch("car-1", rows=2000, seed=i)).status_code
                 for i in range(6)]
    assert codes[0] == 201 and codes[-1] == 429
    stored = codes.count(201)
    assert stored * len(batch[1]) <= 0.5 * (1 << 20) * 1.1


@pytest.mark.parametrize("padding", [{b"padding": b"x" * (64 << 10)},  # one long value
                                     {f"pad{i}".encode(): b"x" * 1000 for i in range(40)}])
def test_padded_file_metadata_is_refused(served: tuple[LocalServer, dict[str, str]],
                                         padding: dict[bytes, bytes]) -> None:
    """Small batches hiding megabytes of key-value metadata: refused past 16 KiB."""
    server, tokens = served
    bid, data = synthetic_batch("car-1", rows=200)
    table = pq.read_table(io.BytesIO(data))
    meta = dict(table.schema.metadata) | padding
    buf = io.BytesIO()
    pq.write_table(table.replace_schema_metadata(meta), buf)
    r = _put(server.url, tokens["car-1"], "car-1", (bid, buf.getvalue()))
    assert r.status_code == 422 and r.json()["refused"] is True
    assert "metadata" in r.json()["detail"] and "over the limit" in r.json()["detail"]


def _raw(url: str, request: bytes) -> bytes:
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(request)
        return s.recv(4096)


def test_content_length_with_transfer_encoding_is_refused(
        served: tuple[LocalServer, dict[str, str]]) -> None:
    server, tokens = served
    bid = synthetic_batch("car-1")[0]
    answer = _raw(server.url, (
        f"PUT /v1/vehicles/car-1/batches/{bid} HTTP/1.1\r\nHost: x\r\n"
        f"Authorization: Bearer {tokens['car-1']}\r\nContent-Length: 5\r\n"
        "Transfer-Encoding: chunked\r\n\r\n0\r\n\r\n").encode())
    assert answer.startswith(b"HTTP/1.1 400")


def test_a_300_digit_version_is_not_found_not_an_error(
        served: tuple[LocalServer, dict[str, str]]) -> None:
    server, _ = served
    for path in (f"metadata/{'9' * 300}.root.json", f"targets/models/{'9' * 300}/"
                 f"{'0' * 64}.bundle.json"):
        r = httpx.get(f"{server.url}/v1/tuf/{path}", timeout=10)
        assert r.status_code == 404, path


def test_a_client_that_goes_away_leaves_no_traceback(
        served: tuple[LocalServer, dict[str, str]]) -> None:
    server, tokens = served
    for _ in range(3):
        s = _stall(server.url, tokens["car-2"], "car-2", length=50_000)
        s.sendall(b"PAR1" + b"\0" * 1000)
        s.close()
    time.sleep(0.5)
    assert _put(server.url, tokens["car-2"], "car-2", synthetic_batch("car-2")).status_code == 201
    log = server.log.read_text()
    assert "Traceback" not in log and "Exception in ASGI" not in log


def test_a_revoked_vehicle_feeds_no_retraining_and_may_be_reinstated(tmp_path: Path) -> None:
    """Revoked: its batches leave retraining (kept on record). Reinstated: a new token, and
    only what it stores from then on counts (it was revoked for a reason)."""
    fleet = Fleet(None, tmp_path / "store")
    try:
        old = fleet.db.add_principal("car-1")
        fleet.db.add_principal("car-2")
        for v in ("car-1", "car-2"):
            fleet.store_batch(v, *synthetic_batch(v, rows=200))
        fleet.db.revoke("car-1")
        assert {b.vehicle_id for b in fleet.db.list_batches(active_only=True)} == {"car-2"}
        assert len(fleet.db.list_batches()) == 2  # kept, for the record
        new = fleet.db.reinstate("car-1", now=datetime.now(UTC) + timedelta(seconds=2))
        assert fleet.db.authenticate(old) is None
        assert fleet.db.authenticate(new) is not None
        # what it stored before it was revoked stays out; what it stores now counts
        assert {b.vehicle_id for b in fleet.db.list_batches(active_only=True)} == {"car-2"}
        fleet.store_batch("car-1", *synthetic_batch("car-1", rows=200, seed=3),
                          now=datetime.now(UTC) + timedelta(seconds=5))
        assert sorted(b.vehicle_id for b in fleet.db.list_batches(active_only=True)) == [
            "car-1", "car-2"]
    finally:
        fleet.close()


def test_published_files_carry_no_path_of_the_server(tmp_path: Path, tiny_bundle: Path) -> None:
    from tests.fleet.trust import init_trust, make_keys, publish

    keys = make_keys(tmp_path / "keys")
    fleet = Fleet(None, tmp_path / "store")
    try:
        init_trust(fleet, keys)
        v = publish(fleet, tiny_bundle, keys)
        data = json.loads((fleet.store.model_dir(v) / "bundle.json").read_text()).get(
            "data") or {}
        assert "/" not in str(data.get("path", ""))
        [release] = (fleet.store.root / "tuf" / "targets").glob("*.release.json")
        assert json.loads(release.read_text())["source"] == tiny_bundle.name
        for p in (fleet.store.root / "tuf" / "metadata").iterdir():
            assert str(tmp_path) not in p.read_text(), p
        assert fleet.db.list_versions()[-1]["source"] == str(tiny_bundle)  # admins keep it
    finally:
        fleet.close()


def test_a_batch_of_a_known_schema_still_passes_the_capped_decoder() -> None:
    """The cap does not refuse honest batches of any size up to the limits."""
    capped = IsolatedValidator(workers=1)
    try:
        for rows in (1, 600, 90_000):
            bid, data = synthetic_batch("car-1", rows=rows)
            assert capped(data, "car-1", bid).rows == rows
    finally:
        capped.close()


def test_a_worker_killed_under_a_batch_costs_the_batch_nothing() -> None:
    """A worker killed by the system (the OOM killer, a stray signal) does not make an
    honest batch "refused": it is judged again in a new pool."""
    import os
    import signal

    capped = IsolatedValidator(workers=1)
    try:
        bid, data = synthetic_batch("car-1", rows=600)
        assert capped(data, "car-1", bid).rows == 600
        pool = capped._pool
        assert pool is not None
        for pid in list(pool._processes):  # type: ignore[attr-defined]
            os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        assert capped(data, "car-1", bid).rows == 600
        assert capped._pool is not pool  # a new pool took over
    finally:
        capped.close()


def test_stalled_bodies_from_many_vehicles_hold_no_slot(tmp_path: Path) -> None:
    """8 vehicles x 2 uploads whose bodies never come (every upload slot, were slots taken
    before the body): an honest vehicle's batch is stored at once all the same."""
    store = tmp_path / "store"
    stallers = [f"stall-{i}" for i in range(8)]
    tokens = _tokens(store, "honest", *stallers)
    with LocalServer(store, extra_args=("--max-uploads", "16")) as server:
        stalled = [_stall(server.url, tokens[v], v) for v in stallers for _ in range(2)]
        try:
            time.sleep(0.5)
            t0 = time.monotonic()
            r = _put(server.url, tokens["honest"], "honest", synthetic_batch("honest"),
                     timeout=20)
            assert r.status_code == 201 and time.monotonic() - t0 < 3.0
        finally:
            for sock in stalled:
                sock.close()


def test_a_vehicle_whose_batches_keep_being_refused_is_turned_away(tmp_path: Path) -> None:
    store = tmp_path / "store"
    tokens = _tokens(store, "car-1")
    with LocalServer(store, extra_args=("--quota-refused", "2")) as server:
        for i in range(2):
            bid = synthetic_batch("car-1", seed=i)[0]
            assert _put(server.url, tokens["car-1"], "car-1",
                        (bid, b"PAR1 not parquet PAR1")).status_code == 422
        r = _put(server.url, tokens["car-1"], "car-1", synthetic_batch("car-1", seed=5))
        assert r.status_code == 429 and "refused as invalid" in r.json()["detail"]
        assert int(r.headers["Retry-After"]) > 3000
        assert not r.json().get("refused")  # turned away for now, not refused for ever


def test_connections_are_capped_per_client_address(tmp_path: Path) -> None:
    """With --max-connections-per-ip 4, four idle connections from 127.0.0.1 fill its share;
    a client at 127.0.0.2 is served all the same."""
    store = tmp_path / "store"
    _tokens(store, "car-1")
    with LocalServer(store, extra_args=("--max-connections-per-ip", "4")) as server:
        host, port = server.url.removeprefix("http://").split(":")
        idle = [socket.create_connection((host, int(port))) for _ in range(4)]
        try:
            time.sleep(0.3)
            with pytest.raises(httpx.TransportError):
                httpx.get(f"{server.url}/healthz", timeout=5)
            other = httpx.Client(transport=httpx.HTTPTransport(local_address="127.0.0.2"))
            with other:
                assert other.get(f"{server.url}/healthz", timeout=5).status_code == 200
        finally:
            for sock in idle:
                sock.close()
        time.sleep(0.3)
        assert httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200


def test_reinstating_a_vehicle_from_the_cli_gives_a_new_token(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from raccon.cli import main

    store = tmp_path / "store"
    _tokens(store, "car-1")
    assert main(["fleet", "reinstate-vehicle", "car-1", "--store", str(store)]) == 2
    assert "no revoked vehicle or administrator 'car-1'" in capsys.readouterr().err
    assert main(["fleet", "revoke-vehicle", "car-1", "--store", str(store)]) == 0
    capsys.readouterr()
    assert main(["fleet", "reinstate-vehicle", "car-1", "--store", str(store)]) == 0
    token = capsys.readouterr().out.strip()
    fleet = Fleet(None, store)
    try:
        who = fleet.db.authenticate(token)
        assert who is not None and who.id == "car-1"
    finally:
        fleet.close()


def test_connections_that_never_finish_their_headers_are_closed(
        served: tuple[LocalServer, dict[str, str]]) -> None:
    """Slowloris: one connection sends nothing, one a byte of its headers every second; the
    server closes both at its header deadline (10 s) instead of holding them for ever."""
    from raccon.fleet.app import HEADER_TIMEOUT_S

    server, _ = served
    host, port = server.url.removeprefix("http://").split(":")
    silent = socket.create_connection((host, int(port)))
    slow = socket.create_connection((host, int(port)))
    t0 = time.monotonic()
    request = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Pad: "
    closed_at: dict[str, float] = {}
    try:
        silent.setblocking(False)
        for i in range(int(HEADER_TIMEOUT_S) + 8):
            try:
                slow.sendall(request[i:i + 1] if i < len(request) else b"a")
            except OSError:
                closed_at.setdefault("slow", time.monotonic() - t0)
            try:
                if silent.recv(1) == b"":
                    closed_at.setdefault("silent", time.monotonic() - t0)
            except BlockingIOError:
                pass
            except OSError:
                closed_at.setdefault("silent", time.monotonic() - t0)
            if len(closed_at) == 2:
                break
            time.sleep(1.0)
    finally:
        silent.close()
        slow.close()
    assert set(closed_at) == {"silent", "slow"}
    assert all(HEADER_TIMEOUT_S - 1 <= t <= HEADER_TIMEOUT_S + 4 for t in closed_at.values())
    assert httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200


def test_the_per_address_cap_counts_an_ipv6_client_by_its_64() -> None:
    from raccon.fleet.app import _address_key

    assert _address_key("2001:db8:1:2:aaaa::1") == _address_key("2001:db8:1:2:bbbb::9")
    assert _address_key("2001:db8:1:3::1") != _address_key("2001:db8:1:2::1")
    assert _address_key("192.0.2.7") == "192.0.2.7"
    assert _address_key("") == ""


def test_a_killed_server_leaves_no_validation_worker_behind(tmp_path: Path) -> None:
    """SIGKILL (a crash, the OOM killer) gives the workers no word: they notice their
    server is gone and exit, instead of waiting for ever with their memory."""
    import os
    import subprocess

    store = tmp_path / "store"
    tokens = _tokens(store, "car-1")
    server = LocalServer(store).start()
    assert server.proc is not None
    assert _put(server.url, tokens["car-1"], "car-1", synthetic_batch("car-1")).status_code == 201
    kids = subprocess.run(["pgrep", "-P", str(server.proc.pid)], capture_output=True,
                          text=True, check=False).stdout.split()
    assert len(kids) >= 2  # the validation workers (and Python's resource tracker)
    server.kill()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(os.path.exists(f"/proc/{k}") for k in kids):
        time.sleep(0.2)
    assert not [k for k in kids if os.path.exists(f"/proc/{k}")]
