"""The fleet service: upload validation, idempotent durable storage, authentication over a real
server on loopback, publishing signed versions, the retraining defences and gate, PostgreSQL."""

from __future__ import annotations

import hashlib
import io
import os
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raccon.fleet import signing
from raccon.fleet.db import FleetDB, FleetDBError
from raccon.fleet.local import LocalServer, synthetic_batch
from raccon.fleet.retrain import clean_rows, gate
from raccon.fleet.service import BatchConflict, Fleet
from raccon.fleet.tuf_repo import TrustError
from raccon.fleet.validate import BatchInvalid, validate_batch
from raccon.onboard.bundle import BundleError
from raccon.vehicle.sync import sync
from tests.fleet.trust import Keys, init_trust, make_keys, publish, root_file

NOW = datetime(2026, 12, 1, 12, 0, tzinfo=UTC)


def _rewrite(data: bytes, change) -> bytes:
    """Read a batch, let ``change(columns dict, metadata dict)`` alter it, write it again."""
    table = pq.read_table(io.BytesIO(data))
    cols = {n: table.column(n) for n in table.column_names}
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    change(cols, meta)
    out = pa.table(cols).replace_schema_metadata(meta)
    buf = io.BytesIO()
    pq.write_table(out, buf)
    return buf.getvalue()


def _set(name: str, values):
    def change(cols, meta):
        arr = cols[name].to_numpy().copy()
        values(arr)
        cols[name] = pa.array(arr)
    return change


# ------------------------------------------------------------------ validation
def test_a_valid_batch_is_described() -> None:
    bid, data = synthetic_batch("car-1", rows=300)
    info = validate_batch(data, "car-1", bid)
    assert (info.rows, info.flagged_rows, info.env) == (300, 0, "highway-day-clear")
    assert info.day == "2026-12-01"


def test_batches_of_earlier_collector_schemas_are_still_stored() -> None:
    """A vehicle not yet updated uploads raccon.dc/3 (no msg_check, guard_lag_s) or
    raccon.dc/2 (no sensor_fault either): accepted; a file that lacks a column its schema
    has, or has one it lacks, is refused."""
    bid, data = synthetic_batch("car-1", rows=300)

    def as_dc3(cols, meta):  # type: ignore[no-untyped-def]
        cols.pop("msg_check")
        cols.pop("guard_lag_s")
        meta["raccon.schema_version"] = "raccon.dc/3"

    def as_dc2(cols, meta):  # type: ignore[no-untyped-def]
        as_dc3(cols, meta)
        cols.pop("sensor_fault")
        meta["raccon.schema_version"] = "raccon.dc/2"

    assert validate_batch(_rewrite(data, as_dc3), "car-1", bid).rows == 300
    assert validate_batch(_rewrite(data, as_dc2), "car-1", bid).rows == 300
    with pytest.raises(BatchInvalid, match="missing sensor_fault"):
        validate_batch(_rewrite(data, lambda c, m: c.pop("sensor_fault")), "car-1", bid)
    with pytest.raises(BatchInvalid, match="missing msg_check"):
        validate_batch(_rewrite(data, lambda c, m: c.pop("msg_check")), "car-1", bid)
    with pytest.raises(BatchInvalid, match="unexpected"):
        validate_batch(_rewrite(data, lambda c, m: m.__setitem__(
            "raccon.schema_version", "raccon.dc/3")), "car-1", bid)
    with pytest.raises(BatchInvalid, match="guard_lag_s has 1 values outside"):
        validate_batch(_rewrite(data, _set("guard_lag_s", lambda a: a.__setitem__(2, 9.0))),
                       "car-1", bid)


@pytest.mark.parametrize(("change", "message"), [
    (_set("gap_m", lambda a: a.__setitem__(7, np.nan)), "gap_m has 1 non-finite"),
    (_set("v2v_accel_mps2", lambda a: a.__setitem__(3, np.inf)), "v2v_accel_mps2 has 1 non-finite"),
    (_set("speed_e_mps", lambda a: a.__setitem__(0, 400.0)), "speed_e_mps has 1 values outside"),
    (_set("mode", lambda a: a.__setitem__(0, 7)), "mode has 1 values outside"),
    (_set("time_s", lambda a: a.__setitem__(5, 0.0)), "not strictly increasing"),
    (lambda c, m: c.pop("gap_m"), "missing gap_m"),
    (lambda c, m: c.__setitem__("extra", c["gap_m"]), "unexpected extra"),
    (lambda c, m: c.__setitem__("gap_m", c["gap_m"].cast(pa.float64())), "gap_m is double"),
    (lambda c, m: m.__setitem__("raccon.vehicle_id", "car-2"), "file says vehicle 'car-2'"),
    (lambda c, m: m.__setitem__("raccon.batch_id", str(uuid.uuid4())), "file says batch"),
    (lambda c, m: m.__setitem__("raccon.env", "mars-day-dusty"), "unknown environment"),
    (lambda c, m: m.__setitem__("raccon.schema_version", "raccon.dc/1"), "schema 'raccon.dc/1'"),
    (lambda c, m: m.__setitem__("raccon.start_utc", "yesterday"), "not an ISO 8601"),
    (lambda c, m: m.pop("raccon.env"), "lacks raccon.env"),
])
def test_invalid_batches_are_refused_with_the_reason(change, message) -> None:
    bid, data = synthetic_batch("car-1", rows=200)
    with pytest.raises(BatchInvalid, match=message):
        validate_batch(_rewrite(data, change), "car-1", bid)


def test_garbage_truncation_size_and_ids_are_refused() -> None:
    bid, data = synthetic_batch("car-1", rows=200)
    with pytest.raises(BatchInvalid, match="not a Parquet file"):
        validate_batch(b"hello" * 10, "car-1", bid)
    with pytest.raises(BatchInvalid, match="PAR1"):
        validate_batch(data[: len(data) // 2], "car-1", bid)
    with pytest.raises(BatchInvalid, match="unreadable"):
        validate_batch(data[:4] + b"\0" * (len(data) - 8) + data[-4:], "car-1", bid)
    with pytest.raises(BatchInvalid, match="over the limit"):
        validate_batch(data, "car-1", bid, max_bytes=len(data) - 1)
    with pytest.raises(BatchInvalid, match="rows, over the limit"):
        validate_batch(data, "car-1", bid, max_rows=100)
    with pytest.raises(BatchInvalid, match="not a UUID"):
        validate_batch(data, "car-1", "../../etc/passwd")


# ------------------------------------------------------------------ storage
def test_same_batch_is_stored_once_and_conflicts_are_refused(tmp_path: Path) -> None:
    fleet = Fleet(None, tmp_path / "store")
    bid, data = synthetic_batch("car-1")
    first = fleet.store_batch("car-1", bid, data)
    again = fleet.store_batch("car-1", bid, data)
    assert (first.status, again.status) == ("stored", "duplicate")
    assert len(fleet.db.list_batches()) == 1
    path = fleet.store.root / first.record.path
    assert path.read_bytes() == data
    assert path.parent.name == "day=2026-12-01" and path.parent.parent.name == "vehicle=car-1"
    _, other = synthetic_batch("car-1", seed=9, batch_id=bid)
    with pytest.raises(BatchConflict):
        fleet.store_batch("car-1", bid, other)
    assert path.read_bytes() == data  # nothing already stored is lost
    with pytest.raises(BatchInvalid):
        fleet.store_batch("car-2", *synthetic_batch("car-1", seed=2))
    assert len(fleet.db.list_batches()) == 1
    # another vehicle using the same batch id stores its own batch; car-1's is untouched
    _, theirs = synthetic_batch("car-2", seed=3, batch_id=bid)
    assert fleet.store_batch("car-2", bid, theirs).status == "stored"
    assert fleet.store_batch("car-1", bid, data).status == "duplicate"
    assert path.read_bytes() == data and len(fleet.db.list_batches()) == 2
    stats = fleet.stats()
    assert (stats["batches"], stats["rows"], stats["flagged_rows"]) == (2, 1200, 0)
    assert stats["batches_per_vehicle"] == {"car-1": 1, "car-2": 1}
    assert not list(fleet.store.tmp.iterdir())
    fleet.close()


def test_racing_uploads_of_one_id_keep_the_acknowledged_bytes(tmp_path: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    fleet = Fleet(None, tmp_path / "store")
    for k in range(20):
        bid = str(uuid.UUID(int=k + 1, version=4))
        a = synthetic_batch("car-1", seed=2 * k, batch_id=bid)[1]
        b = synthetic_batch("car-1", seed=2 * k + 1, batch_id=bid)[1]

        def put(data: bytes, _bid: str = bid) -> str:
            try:
                return fleet.store_batch("car-1", _bid, data).status
            except BatchConflict:
                return "conflict"

        with ThreadPoolExecutor(2) as pool:
            outcomes = sorted(pool.map(put, (a, b)))
        assert outcomes == ["conflict", "stored"]
        rec = fleet.db.get_batch("car-1", bid)
        stored = (fleet.store.root / rec.path).read_bytes()
        assert hashlib.sha256(stored).hexdigest() == rec.sha256
    files = list((fleet.store.root / "logs").rglob("*.parquet"))
    assert len(files) == len(fleet.db.list_batches()) == 20  # the losers removed their files
    fleet.close()


def test_one_server_per_store(tmp_path: Path) -> None:
    from raccon.fleet.store import StoreBusy

    first = Fleet(None, tmp_path / "store", recover=True)
    with pytest.raises(StoreBusy, match="in use"):
        Fleet(None, tmp_path / "store", recover=True)
    Fleet(None, tmp_path / "store").close()  # commands that do not serve may still open it
    first.close()
    Fleet(None, tmp_path / "store", recover=True).close()


def test_tokens_are_hashed_and_revocable(tmp_path: Path) -> None:
    db = FleetDB(f"sqlite:///{tmp_path / 'f.db'}")
    token = db.add_principal("car-1")
    assert db.authenticate(token).id == "car-1"
    raw = (tmp_path / "f.db").read_bytes() + b"".join(
        p.read_bytes() for p in tmp_path.glob("f.db-*"))
    assert token.encode() not in raw  # only the hash is kept
    assert db.authenticate(token[:-1] + "x") is None
    with pytest.raises(FleetDBError, match="already registered"):
        db.add_principal("car-1")
    with pytest.raises(FleetDBError, match="invalid vehicle id"):
        db.add_principal("../car")
    db.revoke("car-1")
    assert db.authenticate(token) is None
    with pytest.raises(FleetDBError, match="no active"):
        db.revoke("car-1")
    db.close()


# ------------------------------------------------------------------ over HTTP
@pytest.fixture
def served(tmp_path: Path) -> Iterator[tuple[LocalServer, dict[str, str]]]:
    fleet = Fleet(None, tmp_path / "store")
    tokens = {pid: fleet.db.add_principal(pid) for pid in ("car-1", "car-2")}
    tokens["ops"] = fleet.db.add_principal("ops", "admin")
    fleet.close()
    with LocalServer(tmp_path / "store", extra_args=("--max-batch-mb", "0.5")) as srv:
        yield srv, tokens


def _put(srv: LocalServer, vehicle: str, bid: str, data: bytes, token: str | None):
    headers = {} if token is None else {"Authorization": f"Bearer {token}"}
    return httpx.put(f"{srv.url}/v1/vehicles/{vehicle}/batches/{bid}", content=data,
                     headers=headers, timeout=30)


def test_uploads_are_authenticated_and_confined_to_the_own_vehicle(served) -> None:
    srv, tok = served
    bid, data = synthetic_batch("car-1")
    assert _put(srv, "car-1", bid, data, None).status_code == 401
    assert _put(srv, "car-1", bid, data, "not-a-token").status_code == 401
    r = _put(srv, "car-1", bid, data, tok["car-2"])  # another vehicle's logs
    assert r.status_code == 403 and "car-2" in r.json()["detail"]
    assert _put(srv, "car-1", bid, data, tok["ops"]).status_code == 403
    r = _put(srv, "car-1", bid, data, tok["car-1"])
    assert r.status_code == 201 and r.json()["status"] == "stored"
    r = _put(srv, "car-1", bid, data, tok["car-1"])
    assert r.status_code == 200 and r.json()["status"] == "duplicate"
    # admin API: needs the administrator token
    assert httpx.get(f"{srv.url}/v1/admin/batches",
                     headers={"Authorization": f"Bearer {tok['car-1']}"}).status_code == 403
    rows = httpx.get(f"{srv.url}/v1/admin/batches",
                     headers={"Authorization": f"Bearer {tok['ops']}"}).json()
    assert [r["batch_id"] for r in rows] == [bid]
    r = httpx.delete(f"{srv.url}/v1/admin/vehicles/car-1",
                     headers={"Authorization": f"Bearer {tok['ops']}"})
    assert r.status_code == 200
    bid2, data2 = synthetic_batch("car-1", seed=5)
    assert _put(srv, "car-1", bid2, data2, tok["car-1"]).status_code == 401  # revoked


def test_bad_uploads_are_refused_and_store_nothing(served) -> None:
    srv, tok = served
    bid, data = synthetic_batch("car-1")
    bad = _rewrite(data, _set("gap_m", lambda a: a.__setitem__(1, np.nan)))
    r = _put(srv, "car-1", bid, bad, tok["car-1"])
    assert r.status_code == 422 and r.json()["refused"] is True
    assert "gap_m has 1 non-finite" in r.json()["detail"]
    big_id, big = synthetic_batch("car-1", rows=20000)
    assert len(big) > 0.5 * (1 << 20)
    r = _put(srv, "car-1", big_id, big, tok["car-1"])
    assert r.status_code == 413 and r.json()["refused"] is True
    stats = httpx.get(f"{srv.url}/v1/admin/stats",
                      headers={"Authorization": f"Bearer {tok['ops']}"}).json()
    assert stats["batches"] == 0
    assert not list((srv.store / "logs").rglob("*.parquet"))
    assert httpx.get(f"{srv.url}/v1/tuf/metadata/timestamp.json").status_code == 404
    schema = httpx.get(f"{srv.url}/openapi.json").json()
    assert "/v1/vehicles/{vehicle_id}/batches/{batch_id}" in schema["paths"]


# ------------------------------------------------------------------ publishing
def _targets(fleet: Fleet) -> Any:
    return fleet.repo().read("targets").signed


def test_publish_signs_versions_in_order(tmp_path: Path, tiny_bundle: Path) -> None:
    keys = make_keys(tmp_path / "keys")
    fleet = Fleet(None, tmp_path / "store")
    init_trust(fleet, keys, now=NOW)
    assert publish(fleet, tiny_bundle, keys, now=NOW) == 1
    assert publish(fleet, tiny_bundle, keys, now=NOW + timedelta(hours=1),
                   expiry_days=2) == 2
    targets = _targets(fleet)
    assert targets.version == 3  # v1 empty (trust-init), then one per release
    assert targets.expires == NOW + timedelta(hours=1, days=2)
    for name in ("bundle.json", "weights.npz"):
        info = targets.targets[f"models/2/{name}"]
        assert info.hashes["sha256"] == signing.file_info(fleet.store.model_dir(2) / name)[
            "sha256"]
    root = fleet.repo().root_md().signed
    root.verify_delegate("targets", fleet.repo().read("targets").signed_bytes,
                         fleet.repo().read("targets").signatures)
    with pytest.raises(BundleError, match="cannot publish"):
        fleet.publish(tmp_path / "keys", keys.targets[:2])
    os.chmod(keys.targets[0], 0o644)
    with pytest.raises(signing.SigningError):
        fleet.publish(tiny_bundle, keys.targets[:2])
    os.chmod(keys.targets[0], 0o600)
    with pytest.raises(TrustError, match="is a public key"):
        fleet.publish(tiny_bundle, [Keys.pub(keys.targets[0])])
    with pytest.raises(TrustError, match="not a targets key"):
        fleet.publish(tiny_bundle, [keys.root[0]])
    assert [v["version"] for v in fleet.db.list_versions()] == [1, 2]
    assert not list(fleet.store.tmp.iterdir())
    fleet.close()


def test_one_targets_key_proposes_and_a_second_publishes(tmp_path: Path,
                                                         tiny_bundle: Path) -> None:
    """The targets threshold (2 of 3): the retraining service's key alone cannot publish."""
    keys = make_keys(tmp_path / "keys")
    fleet = Fleet(None, tmp_path / "store")
    init_trust(fleet, keys)
    prop = fleet.publish(tiny_bundle, keys.targets[:1])
    assert not prop.complete and prop.release["version"] == 1
    assert (len(prop.signed_by), prop.threshold) == (1, 2)
    assert fleet.db.list_versions() == [] and _targets(fleet).version == 1
    with pytest.raises(TrustError, match="a proposal is waiting"):
        fleet.publish(tiny_bundle, keys.targets[1:2])
    with pytest.raises(TrustError, match="signed this proposal already"):
        fleet.approve(keys.targets[:1])
    done = fleet.approve(keys.targets[2:3])
    assert done.complete and _targets(fleet).version == 2
    assert [v["version"] for v in fleet.db.list_versions()] == [1]
    assert fleet.repo().pending() is None
    # a withdrawn proposal leaves no version and no files behind
    assert not fleet.publish(tiny_bundle, keys.targets[:1]).complete
    assert fleet.store.model_dir(2).is_dir()
    assert fleet.withdraw() is not None
    assert not fleet.store.model_dir(2).exists() and fleet.repo().pending() is None
    assert publish(fleet, tiny_bundle, keys) == 2
    fleet.close()


def test_renewal_extends_the_targets_and_changes_nothing_else(tmp_path: Path,
                                                              tiny_bundle: Path) -> None:
    keys = make_keys(tmp_path / "keys")
    fleet = Fleet(None, tmp_path / "store")
    init_trust(fleet, keys, now=NOW)
    publish(fleet, tiny_bundle, keys, now=NOW)
    before = _targets(fleet)
    later = NOW + timedelta(days=80)
    assert not fleet.renew(keys.targets[:1], now=later).complete
    assert fleet.approve(keys.targets[1:2], now=later).complete
    after = _targets(fleet)
    assert after.version == before.version + 1 and after.targets == before.targets
    assert after.expires == later + timedelta(days=90)
    assert [v["version"] for v in fleet.db.list_versions()] == [1]
    fleet.close()


def test_concurrent_publishers_get_consecutive_versions(tmp_path: Path,
                                                       tiny_bundle: Path) -> None:
    from concurrent.futures import ThreadPoolExecutor

    keys = make_keys(tmp_path / "keys")
    first = Fleet(None, tmp_path / "store")
    init_trust(first, keys)
    first.close()

    def one(_: int) -> int:
        fleet = Fleet(None, tmp_path / "store")  # one process each, as two CLI commands
        try:
            return publish(fleet, tiny_bundle, keys)
        finally:
            fleet.close()

    with ThreadPoolExecutor(4) as pool:
        assert sorted(pool.map(one, range(4))) == [1, 2, 3, 4]
    fleet = Fleet(None, tmp_path / "store")
    repo = fleet.repo()
    for v in (1, 2, 3, 4):  # targets v2..v5, each naming its release's files
        targets = repo.read("targets", v + 1).signed
        for name in ("bundle.json", "weights.npz"):
            assert targets.targets[f"models/{v}/{name}"].hashes["sha256"] == \
                signing.file_info(fleet.store.model_dir(v) / name)["sha256"]
    fleet.close()


# ------------------------------------------------------------------ retraining
def test_clean_rows_drop_flags_mitigation_and_their_surroundings() -> None:
    n = 2000
    cols = {"anomaly": np.zeros(n, bool), "no_comm": np.zeros(n, bool),
            "mode": np.zeros(n, np.int8), "comp_accel_mps2": np.zeros(n),
            "pred_accel_mps2": np.zeros(n)}
    cols["anomaly"][1000] = True
    cols["mode"][1500:1510] = 1
    cols["pred_accel_mps2"][300] = 2.0  # one spike above the threshold, never flagged
    keep, why = clean_rows(cols, threshold=0.5, dt_s=0.01, guard_s=1.0)
    assert not keep[900:1101].any() and keep[899] and keep[1101]
    assert not keep[1400:1610].any() and keep[1399] and keep[1610]
    assert not keep[200:401].any() and keep[199]
    assert why["residual_screen"] == 1 and why["flagged_or_mitigating"] == 11
    assert why["kept"] == int(keep.sum()) == n - 201 - 210 - 201


def test_a_small_sustained_bias_is_screened_where_noise_is_not() -> None:
    rng = np.random.default_rng(0)
    n = 6000
    noise = rng.normal(0.0, 0.2, n)  # benign residual noise, never above the threshold
    noise = np.clip(noise, -0.45, 0.45)
    cols = {"anomaly": np.zeros(n, bool), "no_comm": np.zeros(n, bool),
            "mode": np.zeros(n, np.int8), "comp_accel_mps2": noise,
            "pred_accel_mps2": np.zeros(n)}
    keep, why = clean_rows(cols, threshold=0.5, dt_s=0.01, guard_s=1.0, sustained=0.1)
    assert keep.all() and why["sustained_screen"] == 0
    biased = noise.copy()
    biased[3000:4000] += 0.25  # 10 s of a 0.25 m/s^2 bias: under the threshold at every row
    cols["comp_accel_mps2"] = biased
    keep, why = clean_rows(cols, threshold=0.7, dt_s=0.01, guard_s=1.0, sustained=0.1)
    assert not keep[3000:4000].any() and keep[:2500].all() and keep[4500:].all()
    assert why["residual_screen"] == 0 and why["sustained_screen"] > 900


def test_a_batch_with_many_flags_is_quarantined_whole() -> None:
    n = 1000
    cols = {"anomaly": np.zeros(n, bool), "no_comm": np.zeros(n, bool),
            "mode": np.zeros(n, np.int8), "comp_accel_mps2": np.zeros(n),
            "pred_accel_mps2": np.zeros(n)}
    cols["anomaly"][500:530] = True  # 3 % of the rows: an attacked trip
    keep, why = clean_rows(cols, threshold=0.5, dt_s=0.01, guard_s=1.0)
    assert not keep.any() and why["quarantined"] == n - 230
    keep, why = clean_rows(cols, threshold=0.5, dt_s=0.01, guard_s=1.0, quarantine_pct=5.0)
    assert keep.sum() == n - 230 and why["quarantined"] == 0


def test_the_gate_widens_by_the_means_uncertainty_and_no_more() -> None:
    from raccon.fleet.retrain import seed_tolerance

    assert seed_tolerance(0.02, None, 1) == 0.02  # one run: the tolerance asked for
    # three runs 6 % apart: the mean is uncertain by 6 / sqrt(3) = 3.5 %
    assert seed_tolerance(0.02, 0.06, 3) == pytest.approx(0.06 / 3 ** 0.5)
    assert seed_tolerance(0.02, 0.01, 3) == 0.02
    # unstable runs (14 % apart) buy no more than twice the tolerance asked
    assert seed_tolerance(0.02, 0.14, 3) == 0.04
    ok, _ = gate({"mae_mps2": 1.0, "fp_pct": 0.5}, {"mae_mps2": 1.03, "fp_pct": 0.5},
                 seed_tolerance(0.02, 0.06, 3))
    assert ok
    ok, why = gate({"mae_mps2": 1.0, "fp_pct": 0.5}, {"mae_mps2": 1.10, "fp_pct": 0.5},
                   seed_tolerance(0.02, 0.14, 3))
    assert not ok and "worse than the current" in why


def test_gate_publishes_only_what_is_no_worse() -> None:
    cur = {"mae_mps2": 0.10, "fp_pct": 0.5}
    assert gate(None, cur)[0]
    assert gate(cur, {"mae_mps2": 0.101, "fp_pct": 0.55})[0]
    ok, why = gate(cur, {"mae_mps2": 0.11, "fp_pct": 0.5})
    assert not ok and "MAE" in why
    ok, why = gate(cur, {"mae_mps2": 0.09, "fp_pct": 0.8})
    assert not ok and "false positives" in why
    assert not gate(cur, {"mae_mps2": 0.1001, "fp_pct": 0.5}, mae_tolerance=0.0)[0]


# ------------------------------------------------------------------ PostgreSQL
@pytest.fixture
def pg_url() -> Iterator[str]:
    url = os.environ.get("RACCON_TEST_PG_URL")
    if not url:
        if os.environ.get("CI"):
            pytest.fail("RACCON_TEST_PG_URL is not set: .ci/run must start PostgreSQL")
        pytest.skip("no PostgreSQL (set RACCON_TEST_PG_URL; .ci/run starts one)")
    from raccon.fleet.db import make_engine, metadata

    engine = make_engine(url)
    metadata.drop_all(engine)
    engine.dispose()
    yield url


def test_postgresql_back_end_serves_the_same_api(pg_url: str, tmp_path: Path,
                                                 tiny_bundle: Path) -> None:
    fleet = Fleet(pg_url, tmp_path / "store")
    token = fleet.db.add_principal("car-1")
    keys = make_keys(tmp_path / "keys")
    init_trust(fleet, keys)
    assert publish(fleet, tiny_bundle, keys) == 1
    fleet.close()
    with LocalServer(tmp_path / "store", db=pg_url) as srv:
        bid, data = synthetic_batch("car-1")
        assert _put(srv, "car-1", bid, data, token).status_code == 201
        assert _put(srv, "car-1", bid, data, token).status_code == 200
        models = tmp_path / "models"
        assert sync(srv.url, models, trust_root=root_file(tmp_path / "store")).version == 1
    fleet = Fleet(pg_url, tmp_path / "store")
    assert [r.batch_id for r in fleet.db.list_batches()] == [bid]
    assert fleet.db.authenticate(token).id == "car-1"
    fleet.close()


def test_offline_replay_of_a_log_reproduces_the_on_board_predictions(
        tmp_path: Path, tiny_bundle: Path) -> None:
    """Retraining sees exactly the inputs the vehicle computed: replaying a logged drive
    through the feature pipeline gives the logged Predictor output (to float32 rounding),
    mitigation periods (F_max radar gain) included."""
    from raccon.onboard.bundle import load_bundle
    from raccon.training.train import drive_features, predicted_comp
    from raccon.vehicle.drive import drive

    res = drive(tiny_bundle, "highway-day-clear", tmp_path / "logs", "car-1", minutes=0.5,
                seed=4)
    (path,) = res.batches
    t = pq.read_table(path)
    cols = {c: t[c].to_numpy(zero_copy_only=False) for c in t.column_names}
    cols["split"] = np.full(len(cols["time_s"]), "train")
    bundle = load_bundle(tiny_bundle)
    (f,) = drive_features([cols], ["highway-day-clear"], bundle.world)
    pred = predicted_comp(bundle.models["trusted"], f, "trusted", bundle.target("trusted"))
    logged = cols["pred_accel_mps2"][len(cols["time_s"]) - len(pred):]
    assert np.max(np.abs(pred - logged)) < 1e-4


def test_one_vehicle_cannot_dominate_the_training_rows(tmp_path: Path) -> None:
    from raccon.fleet.retrain import fleet_drives
    from raccon.world.config import WorldConfig

    fleet = Fleet(None, tmp_path / "store")
    start = datetime(2026, 12, 1, 8, 0, tzinfo=UTC)
    for i in range(3):
        fleet.store_batch("car-1", *synthetic_batch("car-1", rows=600, seed=i,
                                                    start_utc=start + timedelta(minutes=i)))
    fleet.store_batch("car-2", *synthetic_batch("car-2", rows=600, seed=7))
    feats, prov = fleet_drives(fleet, None, WorldConfig(), base_train_rows=4000,
                               vehicle_cap=0.3)
    assert prov["rows_per_vehicle"] == {"car-1": 1200, "car-2": 600}
    assert prov["rows"]["over_vehicle_cap"] == 600 and len(feats) == 3
    fleet.close()


_VALID = synthetic_batch("car-1", rows=300, seed=11)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 255)), min_size=1, max_size=8),
       st.integers(0, 10**9))
def test_corrupted_bytes_are_refused_cleanly_or_still_valid(flips, cut) -> None:
    """Byte flips and truncation anywhere: a BatchInvalid with a reason, or (when the flips
    hit padding or statistics) a batch that still passes every check; nothing else."""
    bid, data = _VALID
    buf = bytearray(data)
    for pos, value in flips:
        buf[pos % len(buf)] = value
    if cut % 3 == 0:
        buf = buf[: cut % len(buf)]
    try:
        info = validate_batch(bytes(buf), "car-1", bid)
    except BatchInvalid as err:
        assert str(err)
    else:
        assert info.rows == 300


def test_the_log_store_reads_as_one_hive_partitioned_table(tmp_path: Path) -> None:
    import pyarrow.dataset as ds

    fleet = Fleet(None, tmp_path / "store")
    for k, (v, day) in enumerate((("car-1", 1), ("car-1", 2), ("car-2", 1))):
        fleet.store_batch(v, *synthetic_batch(v, rows=100, seed=k,
                                              start_utc=datetime(2026, 12, day, tzinfo=UTC)))
    table = ds.dataset(fleet.store.logs, format="parquet", partitioning="hive").to_table()
    assert table.num_rows == 300
    pairs = sorted(set(zip(table["vehicle"].to_pylist(), table["day"].to_pylist(),
                           strict=True)))
    assert pairs == [("car-1", "2026-12-01"), ("car-1", "2026-12-02"),
                     ("car-2", "2026-12-01")]
    fleet.close()


def test_a_store_opened_with_another_database_is_refused_untouched(tmp_path: Path) -> None:
    from raccon.fleet.store import StoreMismatch

    fleet = Fleet(None, tmp_path / "store")
    rec = fleet.store_batch("car-1", *synthetic_batch("car-1")).record
    fleet.close()
    other = f"sqlite:///{tmp_path / 'other.db'}"
    for url in (other, other):  # a forgotten or mistyped --db, twice
        with pytest.raises(StoreMismatch, match="belongs to another database"):
            Fleet(url, tmp_path / "store", recover=True)
    with pytest.raises(StoreMismatch, match="is not it"):  # a mistyped --store
        Fleet(f"sqlite:///{tmp_path / 'store' / 'fleet.db'}", tmp_path / "elsewhere")
    assert (tmp_path / "store" / rec.path).is_file()  # nothing was moved or deleted
    fleet = Fleet(None, tmp_path / "store", recover=True)
    assert fleet.recovered["orphan_logs"] == 0 and len(fleet.db.list_batches()) == 1
    fleet.close()


def test_republishing_an_installed_version_gives_a_version_vehicles_accept(
        tmp_path: Path, tiny_bundle: Path) -> None:
    keys = make_keys(tmp_path / "keys")
    fleet = Fleet(None, tmp_path / "store")
    init_trust(fleet, keys)
    assert publish(fleet, tiny_bundle, keys) == 1
    assert publish(fleet, fleet.store.model_dir(1), keys) == 2  # roll forward to a known one
    assert sorted(p for p in _targets(fleet).targets) == [
        "models/2/bundle.json", "models/2/weights.npz", "release.json"]
    fleet.close()


@pytest.mark.parametrize("start", ["0001-01-01T00:00:00+01:00", "9999-12-31T23:59:59-01:00",
                                   "1850-01-01T00:00:00+00:00"])
def test_implausible_start_times_are_refused(start: str) -> None:
    bid, data = synthetic_batch("car-1", rows=100)
    with pytest.raises(BatchInvalid, match="raccon.start_utc"):
        validate_batch(_rewrite(data, lambda c, m: m.__setitem__("raccon.start_utc", start)),
                       "car-1", bid)


def test_only_canonical_batch_ids_are_accepted() -> None:
    bid, data = synthetic_batch("car-1", rows=100)
    for other in (bid.upper(), bid.replace("-", ""), f"urn:uuid:{bid}", "{" + bid + "}",
                  "-" * 250 + bid.replace("-", "")):
        with pytest.raises(BatchInvalid, match="canonical"):
            validate_batch(data, "car-1", other)


@pytest.mark.parametrize("n", [1, 7, 300, 1000, 1001, 3000])
def test_screens_keep_the_length_of_short_batches(n: int) -> None:
    cols = {"anomaly": np.zeros(n, bool), "no_comm": np.zeros(n, bool),
            "mode": np.zeros(n, np.int8), "comp_accel_mps2": np.zeros(n),
            "pred_accel_mps2": np.zeros(n)}
    cols["no_comm"][n // 2] = True
    keep, why = clean_rows(cols, threshold=0.5, dt_s=0.01, sustained=0.1, quarantine_pct=100)
    assert keep.shape == (n,)
    lo, hi = max(0, n // 2 - 500), min(n, n // 2 + 501)
    assert not keep[lo:hi].any() and keep[:lo].all() and keep[hi:].all()


def _lie(data: bytes) -> bytes:
    """What a compromised vehicle could upload: every flag cleared, pred set to comp."""
    def change(cols, meta):
        cols["pred_accel_mps2"] = cols["comp_accel_mps2"]
        for name in ("anomaly", "no_comm"):
            cols[name] = pa.array(np.zeros(len(cols[name]), bool))
        for name in ("mode", "choice"):
            cols[name] = pa.array(np.zeros(len(cols[name]), np.int8))
    return _rewrite(data, change)


def test_the_screens_do_not_trust_what_a_vehicle_reports(tmp_path: Path,
                                                         tiny_bundle: Path) -> None:
    """A vehicle under a hidden-braking attack that logs no flag and a perfect prediction:
    the server replays its inputs with its own Predictor and still finds the forged rows."""
    from raccon.attacks.spec import Campaign
    from raccon.fleet.retrain import screen_fleet
    from raccon.onboard.bundle import load_bundle
    from raccon.vehicle.drive import drive

    camp = Campaign.model_validate({"attacks": [
        {"name": "bias", "operation": "mutation", "frequency": "continuous", "start_s": 5,
         "bias": {"kind": "constant", "b": 2.0}, "mechanism": "falsification"}]})
    res = drive(tiny_bundle, "highway-day-clear", tmp_path / "logs", "car-1", minutes=1.0,
                campaign=camp, seed=2, batch_rows=3000)
    fleet = Fleet(None, tmp_path / "store")
    forged = []
    for p in res.batches:
        fleet.store_batch("car-1", p.stem, _lie(p.read_bytes()))
        forged.append(res.forgery_mps2[p.name] > 0.1)
    bundle = load_bundle(tiny_bundle)
    (trip,) = screen_fleet(fleet, bundle, bundle.world,
                           quarantine_pct=100.0)  # two batches, one trip
    assert len(trip.batch_ids) == 2 and trip.keep.shape == (6000,)
    truth = np.concatenate(forged)
    assert truth.sum() > 4000
    assert (trip.keep & truth).sum() < 0.05 * truth.sum()
    assert trip.why["flagged_or_mitigating"] == 0 and trip.why["residual_screen"] > 1000
    fleet.close()
