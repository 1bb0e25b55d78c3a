"""The whole update loop through the command line, against a real server on loopback:
publish, add vehicles, sync, drive with the Data Collector, upload, retrain, sync, drive."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from raccon.cli import main
from raccon.fleet.local import LocalServer
from raccon.fleet.service import Fleet
from raccon.vehicle.sync import current_bundle_dir, installed_version

ATTACK = """
attacks:
  - {name: hide-braking, operation: mutation, frequency: continuous, start_s: 10,
     bias: {kind: constant, b: 1.5}, mechanism: falsification}
"""


def _token(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    capsys.readouterr()
    assert main(list(args)) == 0
    return capsys.readouterr().out.strip().splitlines()[-1]


def _trust(keys: Path, store: Path) -> tuple[Path, list[str]]:
    """Root and targets keys (2 of 3 each) by the CLI, then ``fleet trust-init``; the root
    file to give vehicles, and ``--key`` options of two targets keys (a threshold)."""
    for role in ("root", "targets"):
        for i in (1, 2, 3):
            assert main(["fleet", "keygen", "--out", str(keys), "--name", f"{role}-{i}"]) == 0
    assert main(["fleet", "trust-init", "--store", str(store),
                 "--root-key", str(keys / "root-1.key"), "--root-key", str(keys / "root-2.key"),
                 "--root-key", str(keys / "root-3.pub"),
                 "--targets-key", str(keys / "targets-1.key"),
                 "--targets-key", str(keys / "targets-2.key"),
                 "--targets-key", str(keys / "targets-3.pub")]) == 0
    return (store / "tuf" / "metadata" / "1.root.json",
            ["--key", str(keys / "targets-1.key"), "--key", str(keys / "targets-2.key")])


def test_the_whole_loop(tmp_path: Path, tiny_dataset: Path, tiny_bundle: Path,
                        capsys: pytest.CaptureFixture[str]) -> None:
    store, keys = tmp_path / "store", tmp_path / "keys"
    fleet_opts = ["--store", str(store)]
    root, two_keys = _trust(keys, store)
    assert main(["fleet", "publish", "--model", str(tiny_bundle), *two_keys, *fleet_opts]) == 0
    tokens = {v: _token(capsys, "fleet", "add-vehicle", v, *fleet_opts)
              for v in ("car-1", "car-2")}
    (tmp_path / "attack.yaml").write_text(ATTACK)
    with LocalServer(store) as srv:
        models = {v: tmp_path / v / "models" for v in tokens}
        logs = {v: tmp_path / v / "logs" for v in tokens}
        for v in tokens:
            assert main(["vehicle", "sync", "--server", srv.url, "--trust-root", str(root),
                         "--models", str(models[v])]) == 0
            assert installed_version(models[v]) == 1
        assert main(["vehicle", "drive", "--models", str(models["car-1"]), "--env",
                     "highway-day-clear", "--minutes", "1.5", "--logs", str(logs["car-1"]),
                     "--vehicle-id", "car-1", "--seed", "3"]) == 0
        assert main(["vehicle", "drive", "--models", str(models["car-2"]), "--env",
                     "highway-day-clear", "--minutes", "1", "--logs", str(logs["car-2"]),
                     "--vehicle-id", "car-2", "--attacks", str(tmp_path / "attack.yaml")]) == 0
        assert len(list(logs["car-1"].glob("*.parquet"))) == 2  # 1.5 min: two batches
        # another vehicle's logs are refused and stay pending
        assert main(["vehicle", "upload", "--server", srv.url, "--token", tokens["car-1"],
                     "--logs", str(logs["car-2"])]) == 2
        assert len(list(logs["car-2"].glob("*.parquet"))) == 1
        for v in tokens:
            assert main(["vehicle", "upload", "--server", srv.url, "--token", tokens[v],
                         "--logs", str(logs[v])]) == 0
            assert not list(logs[v].glob("*.parquet"))
            assert list((logs[v] / "sent").glob("*.parquet"))
        fleet = Fleet(None, store)
        recs = fleet.db.list_batches()
        assert sorted(r.vehicle_id for r in recs) == ["car-1", "car-1", "car-2"]
        attacked = [r for r in recs if r.vehicle_id == "car-2"][0]
        assert attacked.flagged_rows > 0  # the detector flagged the attack on board
        fleet.close()

        # the gate is tested on its own below; here it must let the candidate through (two
        # epochs on one minute of data are far from converged, so MAE moves a lot). The
        # retraining service holds one targets key: it proposes, a release key approves.
        capsys.readouterr()
        rc = main(["fleet", "retrain", "--data", str(tiny_dataset), "--key",
                   str(keys / "targets-1.key"), "--epochs", "2", "--mae-tolerance", "100",
                   "--fp-tolerance", "100", "--vehicle-cap", "10", *fleet_opts])
        assert rc == 0
        assert "proposed as version 2, waiting for approval" in capsys.readouterr().out
        fleet = Fleet(None, store)
        assert fleet.current_bundle_dir().name == "1"  # type: ignore[union-attr]
        fleet.close()
        assert main(["vehicle", "sync", "--server", srv.url, "--models",
                     str(models["car-1"])]) == 0
        assert installed_version(models["car-1"]) == 1  # nothing new for vehicles yet
        assert main(["fleet", "approve", "--key", str(keys / "targets-3.key"), "--yes",
                     *fleet_opts]) == 0
        fleet = Fleet(None, store)
        v2 = fleet.current_bundle_dir()
        assert v2 is not None and v2.name == "2"
        meta = json.loads((v2 / "bundle.json").read_text())
        prov = meta["data"]["fleet"]
        assert sorted(prov["batches_used"]) == sorted(r.batch_id for r in recs)
        assert prov["rows"]["flagged_or_mitigating"] >= attacked.flagged_rows
        report = json.loads(fleet.db.latest_version()["report"])
        assert set(report) >= {"candidate", "current", "reference", "seeds"}
        # three training runs (the default --seeds 3): the gate judged their mean, and the
        # published model is the run of median MAE, not the luckiest
        seeds = report["seeds"]
        assert [r["seed"] for r in seeds] == [0, 1, 2]
        maes = [r["mae_mps2"] for r in seeds]
        assert report["candidate"]["mae_mps2"] == pytest.approx(sum(maes) / 3)
        median_seed = sorted(seeds, key=lambda r: r["mae_mps2"])[1]["seed"]
        assert meta["training"]["seed"] == median_seed == report["published_seed"]
        assert report["published_run"]["seed"] == median_seed
        spread = report["mae_spread"]  # the mean's uncertainty, within [asked, 2 x asked]
        assert report["mae_tolerance"] == pytest.approx(min(max(100.0, spread / 3 ** 0.5),
                                                            200.0))
        fleet.close()

        assert main(["vehicle", "sync", "--server", srv.url, "--models",
                     str(models["car-1"])]) == 0
        assert installed_version(models["car-1"]) == 2
        shutil.rmtree(logs["car-1"])
        assert main(["vehicle", "drive", "--models", str(models["car-1"]), "--env",
                     "highway-day-clear", "--minutes", "0.5", "--logs", str(logs["car-1"]),
                     "--vehicle-id", "car-1"]) == 0
        (batch,) = logs["car-1"].glob("*.parquet")
        md = pq.read_schema(batch).metadata
        assert md[b"raccon.model_version"].decode() == meta["model_version"]
        assert current_bundle_dir(models["car-1"]) == models["car-1"] / "versions" / "2"

        # a revoked vehicle can no longer upload; its batch stays pending
        assert main(["fleet", "revoke-vehicle", "car-1", *fleet_opts]) == 0
        assert main(["vehicle", "upload", "--server", srv.url, "--token", tokens["car-1"],
                     "--logs", str(logs["car-1"])]) == 2
        assert batch.exists()


def test_retrain_keeps_the_current_version_when_the_candidate_is_worse(
        tmp_path: Path, tiny_dataset: Path, tiny_bundle: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    store, keys = tmp_path / "store", tmp_path / "keys"
    _, two_keys = _trust(keys, store)
    assert main(["fleet", "publish", "--model", str(tiny_bundle), *two_keys,
                 "--store", str(store)]) == 0
    capsys.readouterr()
    # one epoch (the current version had two) cannot match it with no tolerance
    rc = main(["fleet", "retrain", "--data", str(tiny_dataset), *two_keys,
               "--epochs", "1", "--mae-tolerance", "0",
               "--fp-tolerance", "0", "--store", str(store)])
    out = capsys.readouterr().out
    assert rc == 3, out
    assert "not published" in out and "kept version 1" in out
    fleet = Fleet(None, store)
    assert [v["version"] for v in fleet.db.list_versions()] == [1]
    assert not list(fleet.store.tmp.iterdir())
    fleet.close()


def test_fleet_commands_refuse_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                         ) -> None:
    assert main(["fleet", "add-vehicle", "../etc", "--store", str(tmp_path / "s")]) == 2
    assert "invalid vehicle id" in capsys.readouterr().err
    assert main(["fleet", "status", "--db", "mysql://x/y", "--store", str(tmp_path / "s")]) == 2
    assert "unsupported database" in capsys.readouterr().err
    assert main(["fleet", "publish", "--model", str(tmp_path), "--key",
                 str(tmp_path / "nokey"), "--store", str(tmp_path / "s")]) == 2
    assert main(["vehicle", "drive", "--models", str(tmp_path / "none"), "--env",
                 "highway-day-clear", "--logs", str(tmp_path / "l"), "--vehicle-id", "c"]) == 2
    assert "no model is installed" in capsys.readouterr().err


def test_upload_resumes_after_the_server_was_unreachable(tmp_path: Path) -> None:
    from raccon.fleet.local import free_port, synthetic_batch
    from raccon.vehicle.upload import upload

    store, logs = tmp_path / "store", tmp_path / "logs"
    logs.mkdir()
    fleet = Fleet(None, store)
    token = fleet.db.add_principal("car-1")
    fleet.close()
    ids = []
    for k in range(4):
        bid, data = synthetic_batch("car-1", seed=k)
        (logs / f"{bid}.parquet").write_bytes(data)
        ids.append(bid)
    port = free_port()
    naps: list[float] = []
    rep = upload(f"http://127.0.0.1:{port}", token, logs, retries=2, sleep=naps.append)
    assert rep.error and "ConnectError" in rep.error and sorted(rep.pending) == sorted(ids)
    assert naps == [0.5, 1.0]  # backed off, then gave up: nothing marked sent
    assert len(list(logs.glob("*.parquet"))) == 4
    with LocalServer(store, port=port) as srv:
        rep = upload(srv.url, token, logs)
    assert rep.error is None and sorted(rep.sent) == sorted(ids)
    assert not list(logs.glob("*.parquet")) and len(list((logs / "sent").iterdir())) == 4


def _self_signed(tmp_path: Path) -> tuple[Path, Path]:
    """A certificate for 127.0.0.1 (its own CA), made with ``cryptography``."""
    import datetime as dt
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "raccon-test")])
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name)
            .public_key(key.public_key()).serial_number(1)
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName(
                [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    cert_path, key_path = tmp_path / "cert.pem", tmp_path / "key.pem"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                           serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return cert_path, key_path


def test_https_upload_and_sync_and_unreadable_batches_set_aside(
        tmp_path: Path, tiny_bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from raccon.fleet.local import synthetic_batch

    cert, key = _self_signed(tmp_path)
    store, keys = tmp_path / "store", tmp_path / "keys"
    root, two_keys = _trust(keys, store)
    assert main(["fleet", "publish", "--model", str(tiny_bundle), *two_keys,
                 "--store", str(store)]) == 0
    token = _token(capsys, "fleet", "add-vehicle", "car-1", "--store", str(store))
    logs = tmp_path / "logs"
    logs.mkdir()
    bid, data = synthetic_batch("car-1")
    (logs / f"{bid}.parquet").write_bytes(data)
    (logs / "0f0f0f0f-0000-4000-8000-000000000000.parquet").write_bytes(data[:100])  # cut
    with LocalServer(store, tls=(cert, key)) as srv:
        assert srv.url.startswith("https://")
        # without the fleet's CA the certificate is not trusted: nothing is sent
        assert main(["vehicle", "upload", "--server", srv.url, "--token", token,
                     "--logs", str(logs)]) == 2
        assert (logs / f"{bid}.parquet").exists()
        assert main(["vehicle", "upload", "--server", srv.url, "--token", token,
                     "--logs", str(logs), "--ca-cert", str(cert)]) == 0
        assert (logs / "sent" / f"{bid}.parquet").exists()
        assert (logs / "rejected" / "0f0f0f0f-0000-4000-8000-000000000000.reason.txt"
                ).read_text().startswith("unreadable")
        assert main(["vehicle", "sync", "--server", srv.url, "--trust-root", str(root),
                     "--models", str(tmp_path / "m"), "--ca-cert", str(cert)]) == 0
        assert installed_version(tmp_path / "m") == 1


def test_the_gate_reads_false_positives_on_rows_no_calibration_saw(tiny_dataset: Path,
                                                                    tiny_bundle: Path) -> None:
    """The thresholds are calibrated on the train and val rows, so the gate's false positives
    come from the test rows: val rows whose residuals are made huge move the FP on val, not
    the FP the gate reads; the MAE stays on val."""
    import dataclasses

    import numpy as np

    from raccon.fleet.retrain import reference_scores
    from raccon.onboard.bundle import load_bundle
    from raccon.training.train import dataset_features

    bundle = load_bundle(tiny_bundle)
    feats = dataset_features(tiny_dataset)
    gate_view = reference_scores(bundle, feats, "val", fp_split="test")
    bad = {env: dataclasses.replace(f, y=np.where(f.split == "val", f.y + 50.0, f.y))
           for env, f in feats.items()}
    worse = reference_scores(bundle, bad, "val", fp_split="test")
    assert worse["fp_pct"] == gate_view["fp_pct"]
    assert worse["mae_mps2"] > gate_view["mae_mps2"] + 10.0
    assert reference_scores(bundle, bad, "val")["fp_pct"] > 50.0  # on val: every message
