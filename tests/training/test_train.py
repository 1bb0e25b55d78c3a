"""Training: features, reproducibility, the bundle it writes, and the CLI around it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from raccon.cli import main
from raccon.data.dataset import build_dataset
from raccon.onboard.bundle import BundleError, load_bundle, save_bundle
from raccon.onboard.features import PAPER_FEATURES, TRUSTED_FEATURES
from raccon.training import MlpRegressor, dataset_features, message_fp_pct, train_bundle
from raccon.training.thresholds import METHOD
from raccon.training.train import WARMUP_S, predicted_comp
from raccon.world.environments import parse_env_list

ENVS = ("highway-day-clear", "city-day-rainy")
EPOCHS = 8
BATCH = 128
# highway cruising is predictable; city-day-rainy's 2 minutes are mostly a standstill at red
# lights, where the gap sits at G_min = g_safe and the COMP output chatters between the gap law
# and collision-avoidance braking (-D_max), which no input of the shared network reveals
MAX_TEST_MAE = {"highway-day-clear": 0.3, "city-day-rainy": 0.8}


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("ds")
    build_dataset(out, parse_env_list(",".join(ENVS)), minutes=2.0)
    return out


@pytest.fixture(scope="module")
def features(data_dir: Path) -> dict:
    return dataset_features(data_dir)


@pytest.fixture(scope="module")
def bundle_dir(data_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("models") / "m"
    seen: list[float] = []
    path = train_bundle(data_dir, out, epochs=EPOCHS, batch_size=BATCH, seed=0,
                        progress=seen.append)
    assert seen and all(0.0 <= f <= 1.0 for f in seen) and seen[-1] == 1.0
    assert seen == sorted(seen)
    return path


def test_features_cover_every_env_after_the_warm_up(features: dict) -> None:
    assert set(features) == set(ENVS)
    for f in features.values():
        n = len(f.y)
        assert n == 12000 - round(WARMUP_S / 0.01)  # 2 min at 100 Hz less the warm-up
        assert f.paper_X.shape == (n, len(PAPER_FEATURES))
        assert f.trusted_X.shape == (n, len(TRUSTED_FEATURES))
        assert f.time_s[0] == pytest.approx(WARMUP_S) and np.all(np.diff(f.time_s) > 0)
        assert np.isfinite(f.paper_X).all() and np.isfinite(f.trusted_X).all()
        assert {"train", "val", "test"} <= set(f.split)
        # the filtered gap tracks the radar gap
        gap_prev = f.paper_X[:, 3]
        assert np.mean(np.abs(f.trusted_X[:, 0] - gap_prev)) < 0.2


def test_each_world_of_a_mix_is_replayed_as_its_own_drive(tmp_path: Path) -> None:
    """A data set of several worlds holds one drive per world, end to end in one file; the
    features replay each as the drive it was: the filter starts afresh at each change of
    world (its warm-up dropped), so the filtered gap tracks the radar from the first row on.
    Replayed as one drive, the filter took the jump for an outlier and tracked a gap metres
    off for seconds (up to 5.4 m here, 9 s of it more than 1.5 m off, in train rows)."""
    envs = parse_env_list("highway-day-clear,city-day-clear")
    build_dataset(tmp_path, envs, minutes=3.0, seed=4, worlds=3)
    feats = dataset_features(tmp_path)
    for name, f in feats.items():
        for start in (0.0, 60.0, 120.0):  # the three worlds, each missing only its warm-up
            mine = (f.time_s >= start) & (f.time_s < start + 60.0)
            assert f.time_s[mine][0] == pytest.approx(start + WARMUP_S)
            assert mine.sum() == 6000 - round(WARMUP_S / 0.01)
        off = np.abs(f.trusted_X[:, 0] - f.gap_m)  # filtered gap against this step's radar
        assert off.max() < 0.5, (name, float(off.max()), float(f.time_s[np.argmax(off)]))


def test_features_handle_unequal_lengths(data_dir: Path, features: dict,
                                         tmp_path: Path) -> None:
    import pyarrow.parquet as pq

    from raccon.data.dataset import _file_sha256

    short = tmp_path / "ds"
    shutil.copytree(data_dir, short)
    rel = f"data/{ENVS[1]}.parquet"
    table = pq.read_table(short / rel)
    pq.write_table(table.slice(0, 7000), short / rel)
    manifest = json.loads((short / "manifest.json").read_text())
    manifest["files"][rel] = {"rows": 7000, "sha256": _file_sha256(short / rel)}
    (short / "manifest.json").write_text(json.dumps(manifest))
    got = dataset_features(short)
    assert len(got[ENVS[1]].y) == 7000 - 100 and len(got[ENVS[0]].y) == len(features[ENVS[0]].y)
    # rows are independent in the batch: the shortened drive's features are unchanged
    np.testing.assert_array_equal(got[ENVS[1]].trusted_X, features[ENVS[1]].trusted_X[:6900])
    np.testing.assert_array_equal(got[ENVS[0]].trusted_X, features[ENVS[0]].trusted_X)


def _xy(features: dict, split: str) -> tuple[np.ndarray, np.ndarray]:
    X = np.concatenate([f.trusted_X[f.split == split] for f in features.values()])
    y = np.concatenate([f.y[f.split == split] for f in features.values()])
    return X, y


def test_training_is_reproducible_and_seed_dependent(features: dict) -> None:
    X, y = _xy(features, "train")
    Xv, yv = _xy(features, "val")
    fits = [MlpRegressor(hidden=8, epochs=2, seed=s).fit(X, y, Xv, yv) for s in (3, 3, 4)]
    a, b, c = (f.mlp_ for f in fits)
    for wa, wb in zip(a.weights + a.biases, b.weights + b.biases, strict=True):
        np.testing.assert_array_equal(wa, wb)
    assert fits[0].val_mae_ == fits[1].val_mae_
    assert not np.array_equal(a.weights[0], c.weights[0])
    assert 1 <= fits[0].best_epoch_ <= 2
    with pytest.raises(RuntimeError, match="not fitted"):
        MlpRegressor().predict(X)


def test_a_network_fitted_on_some_inputs_ignores_the_others(features: dict) -> None:
    """``inputs``: fitted on those columns alone, exported over all of them with zero
    weights on the rest, so that what the other columns hold changes nothing it predicts;
    the same fit as on the columns alone."""
    X, y = _xy(features, "train")
    Xv, yv = _xy(features, "val")
    part = MlpRegressor(hidden=8, epochs=2, seed=3, inputs=[1, 2, 3]).fit(X, y, Xv, yv)
    alone = MlpRegressor(hidden=8, epochs=2, seed=3).fit(X[:, 1:4], y, Xv[:, 1:4], yv)
    assert part.mlp_.inputs_read == (1, 2, 3) and part.mlp_.n_features == X.shape[1]
    assert alone.mlp_.inputs_read == (0, 1, 2)
    scrambled = Xv.copy()
    scrambled[:, [0, 4, 5, 6, 7]] = np.random.default_rng(0).normal(
        0.0, 50.0, (len(Xv), 5))
    np.testing.assert_array_equal(part.predict(scrambled), part.predict(Xv))
    np.testing.assert_allclose(part.predict(Xv), alone.predict(Xv[:, 1:4]), atol=1e-12)
    for bad in ([], [1, 1], [8], [-1], [1.7], [True, False], ["gap_kf_m"], [[1, 2]], 3):
        with pytest.raises(ValueError, match=r"inputs: got"):
            MlpRegressor(epochs=1, inputs=bad).fit(X, y, Xv, yv)  # type: ignore[arg-type]


def test_the_trusted_predictor_reads_only_the_track_by_default(bundle_dir: Path,
                                                                features: dict) -> None:
    """The bundle's trusted Predictor (and the Response Estimator, the same network) reads
    P's radar track alone: how the ego drives (gap, own speed and acceleration, relative
    speed) changes nothing it predicts. The paper Predictor reads all its inputs."""
    from raccon.onboard.features import TRACK_FEATURES

    b = load_bundle(bundle_dir)
    read = [TRUSTED_FEATURES[i] for i in b.models["trusted"].inputs_read]
    assert read == list(TRACK_FEATURES)
    assert b.models["response_estimator"].inputs_read == b.models["trusted"].inputs_read
    assert b.models["paper"].inputs_read == tuple(range(len(PAPER_FEATURES)))
    f = features[ENVS[0]]
    other = f.trusted_X.copy()
    ego = [i for i, name in enumerate(TRUSTED_FEATURES) if name not in TRACK_FEATURES]
    other[:, ego] *= 1.7
    mlp = b.models["trusted"]
    np.testing.assert_array_equal(mlp.predict(other), mlp.predict(f.trusted_X))


def test_train_bundle_reproduces_bit_for_bit_whatever_the_workers(
        data_dir: Path, bundle_dir: Path, tmp_path: Path) -> None:
    """The same bundle again, its two networks now fitted at once, one in a worker process
    (``bundle_dir`` fitted them one after the other in this one)."""
    from raccon.world.executor import Shards

    seen: list[float] = []
    with Shards(2) as pool:
        again = train_bundle(data_dir, tmp_path / "again", epochs=EPOCHS, batch_size=BATCH,
                             seed=0, workers=pool, progress=seen.append)
        assert pool._pool is not None  # a worker fitted one
    # the bar moved with the epochs of the network fitted here
    assert len(seen) > 4 and seen == sorted(seen) and seen[-1] >= 0.98
    with np.load(bundle_dir / "weights.npz") as z1, np.load(again / "weights.npz") as z2:
        assert z1.files == z2.files
        for k in z1.files:
            np.testing.assert_array_equal(z1[k], z2[k])
    m1, m2 = load_bundle(bundle_dir), load_bundle(again)
    assert m1.version == m2.version
    assert m1.meta.thresholds.per_env == m2.meta.thresholds.per_env


def test_bundle_contents(bundle_dir: Path, features: dict, data_dir: Path) -> None:
    b = load_bundle(bundle_dir)
    meta = b.meta
    assert meta.schema_version == "raccon.bundle/2" and b.migrated_from is None
    assert b.version.startswith("1-") and b.default_predictor == "trusted"
    th = meta.thresholds
    assert th.method == METHOD and th.persistence_steps == 5 == b.persistence_steps
    assert th.split is None  # the method names the rows; older vehicles know one split only
    for pred in ("paper", "trusted"):
        table = b.thresholds(pred)
        assert set(table) == set(ENVS)
        assert all(np.isfinite(v) and v > 0 for v in table.values())
    assert meta.models["response_estimator"].same_as == "trusted"
    assert b.target("paper") == "comp_accel"  # the paper's design
    assert b.target("trusted") == b.target("response_estimator") == "v2v_accel"
    for w1, w2 in zip(b.models["trusted"].weights, b.models["response_estimator"].weights,
                      strict=True):
        np.testing.assert_array_equal(w1, w2)
    manifest = json.loads((data_dir / "manifest.json").read_text())
    assert meta.data is not None and meta.data.manifest_sha256 == manifest["content_sha256"]
    assert meta.data.environments == list(ENVS) and meta.data.fleet is None
    assert b.world.model_dump() == manifest["world"]  # the nominal world the data came from
    assert b.kalman_jerk_psd == 0.5
    assert set(meta.versions) >= {"raccon", "numpy", "torch", "python"}
    assert meta.training is not None and meta.training.epochs == EPOCHS
    assert 1 <= meta.training.best_epoch["trusted"] <= EPOCHS
    # the trusted Predictor's thresholds widen beyond the training worlds; the paper's not
    assert b.adaptive("paper") is None
    adaptive = b.adaptive("trusted")
    assert adaptive is not None and set(adaptive.reference) == set(ENVS)
    for env, f in features.items():
        ratio = np.sqrt(f.noise_nis)
        assert adaptive.reference[env] == pytest.approx(float(np.median(ratio)))
        assert 0.7 < adaptive.reference[env] < 1.3  # the nominal radar: a ratio near 1
        assert adaptive.jerk_reference[env] == pytest.approx(
            float(np.percentile(np.abs(f.accel_change), 99)))
    # the file is exactly the validated model
    raw = json.loads((bundle_dir / "bundle.json").read_text())
    assert raw["schema_version"] == "raccon.bundle/2"
    assert raw["created_utc"].endswith("Z") and raw["world"] == manifest["world"]
    for env, f in features.items():
        test = f.split == "test"
        pred = predicted_comp(b.models["trusted"], f, "trusted", b.target("trusted"))
        mae = float(np.mean(np.abs(pred[test] - f.y[test])))
        assert mae == pytest.approx(meta.metrics["mae_test"]["trusted"][env])
        assert mae < MAX_TEST_MAE[env], env
        # the recorded thresholds meet the target on the calibration rows (train and val),
        # and are the smallest that do, up to the margin: 0.9 x a threshold misses it
        calib = (f.split == "train") | (f.split == "val")
        for pred in ("paper", "trusted"):
            resid = np.abs(f.y - predicted_comp(b.models[pred], f, pred, b.target(pred)))
            thr = b.thresholds(pred)[env]
            fp = message_fp_pct(resid, f.v2v_seq, thr, 5, mask=calib)
            assert th.target_fp_pct is not None and fp <= th.target_fp_pct
            floor = 0.75 * float(np.median(list(b.thresholds(pred).values())))
            if thr > floor * 1.01:  # not raised to the floor
                assert message_fp_pct(resid, f.v2v_seq, thr / 1.1 * 0.999, 5,
                                      mask=calib) > th.target_fp_pct


def test_cli_train_and_model_info(data_dir: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli-model"
    assert main(["train", "--data", str(data_dir), "--out", str(out), "--epochs", "2",
                 "--hidden", "8", "--seed", "1"]) == 0
    version = load_bundle(out).version
    printed = capsys.readouterr().out
    assert version in printed and ENVS[0] in printed
    assert main(["model", "info", str(out)]) == 0
    printed = capsys.readouterr().out
    for text in (version, METHOD, ENVS[1], "torch", "lag", "reads 4"):
        assert text in printed
    everything = tmp_path / "all-inputs"
    assert main(["train", "--data", str(data_dir), "--out", str(everything), "--epochs", "1",
                 "--hidden", "8", "--trusted-inputs", "all"]) == 0
    read = load_bundle(everything).models["trusted"].inputs_read
    assert read == tuple(range(len(TRUSTED_FEATURES)))
    # a trusted network that predicts COMP's output needs the gap and the own speed: it
    # reads everything unless told otherwise
    comp = tmp_path / "comp-target"
    assert main(["train", "--data", str(data_dir), "--out", str(comp), "--epochs", "1",
                 "--hidden", "8", "--target", "comp_accel"]) == 0
    assert load_bundle(comp).models["trusted"].inputs_read == read
    # the fleet retrains a candidate that reads what the current bundle reads
    from raccon.fleet.retrain import adaptation_of

    assert adaptation_of(load_bundle(everything))["trusted_inputs"] == "all"
    assert adaptation_of(load_bundle(out))["trusted_inputs"] == "track"
    capsys.readouterr()
    assert main(["train", "--data", str(data_dir), "--out", str(tmp_path / "x"),
                 "--trusted-inputs", "ego"]) == 2
    assert "--trusted-inputs" in capsys.readouterr().err
    # a second train into the same directory is refused
    assert main(["train", "--data", str(data_dir), "--out", str(out), "--epochs", "1"]) == 2
    assert "already holds a bundle" in capsys.readouterr().err


def _corrupt_schema(p: Path) -> None:
    meta = json.loads((p / "bundle.json").read_text())
    meta["schema_version"] = "raccon.bundle/0"
    (p / "bundle.json").write_text(json.dumps(meta))


def _corrupt_features(p: Path) -> None:
    meta = json.loads((p / "bundle.json").read_text())
    meta["models"]["trusted"]["features"] = meta["models"]["trusted"]["features"][:-1]
    (p / "bundle.json").write_text(json.dumps(meta))


def _truncate_weights(p: Path) -> None:
    data = (p / "weights.npz").read_bytes()
    (p / "weights.npz").write_bytes(data[: len(data) // 2])


@pytest.mark.parametrize(("corrupt", "message"), [
    (_corrupt_schema, "schema"),
    (_corrupt_features, "features"),
    (_truncate_weights, "weights.npz"),
])
def test_corrupt_bundle_exits_2_with_a_message(bundle_dir: Path, tmp_path: Path, capsys,
                                                corrupt, message: str) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(bundle_dir, bad)
    corrupt(bad)
    assert main(["model", "info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    if corrupt is not _truncate_weights:
        with pytest.raises(BundleError, match=message):
            load_bundle(bad)


def test_load_bundle_reports_truncated_weights(bundle_dir: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    shutil.copytree(bundle_dir, bad)
    _truncate_weights(bad)
    with pytest.raises(BundleError, match="weights.npz"):
        load_bundle(bad)


def test_missing_bundle_and_data(tmp_path: Path, capsys) -> None:
    assert main(["model", "info", str(tmp_path / "nothing")]) == 2
    assert "no bundle.json" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "m")]) == 2
    assert "manifest" in capsys.readouterr().err


def test_bundles_are_never_overwritten(bundle_dir: Path, data_dir: Path) -> None:
    b = load_bundle(bundle_dir)
    before = (bundle_dir / "bundle.json").read_text()
    with pytest.raises(BundleError, match="already holds a bundle"):
        save_bundle(bundle_dir, b.meta, b.models)
    with pytest.raises(BundleError, match="already holds a bundle"):
        train_bundle(data_dir, bundle_dir, epochs=1)
    assert (bundle_dir / "bundle.json").read_text() == before


def test_comp_mapping_reproduces_the_logged_comp_output(features: dict) -> None:
    # with the true V2V value as the "prediction", the v2v_accel mapping gives a_E^C exactly
    for f in features.values():
        np.testing.assert_allclose(f.comp(f.v2v_accel_mps2, "v2v_accel"), f.y, atol=1e-4)
        assert f.comp(f.y, "comp_accel") is f.y


def test_v2v_accel_target(data_dir: Path, bundle_dir: Path, tmp_path: Path) -> None:
    path = train_bundle(data_dir, tmp_path / "v2v", epochs=EPOCHS, batch_size=BATCH,
                        target="v2v_accel")
    b, ref = load_bundle(path), load_bundle(bundle_dir)
    for name in ("paper", "trusted", "response_estimator"):
        assert b.target(name) == "v2v_accel"
    for pred in ("paper", "trusted"):
        assert all(np.isfinite(v) and v > 0 for v in b.thresholds(pred).values())
    # the default bundle already trains the trusted predictor on v2v_accel: same networks
    for env in ENVS:
        assert (b.meta.metrics["mae_test"]["trusted"][env]
                == ref.meta.metrics["mae_test"]["trusted"][env])
    # the paper-faithful predictor on v2v_accel repeats the previous V2V value: a threshold
    # far below the comp_accel one (the design trap)
    for env in ENVS:
        assert b.thresholds("paper")[env] < ref.thresholds("paper")[env]
    with pytest.raises(ValueError, match="unknown target"):
        train_bundle(data_dir, tmp_path / "x", target="speed")


def test_cli_train_refuses_an_allowance_for_fixed_thresholds(data_dir: Path, tmp_path: Path,
                                                             capsys) -> None:
    assert main(["train", "--data", str(data_dir), "--out", str(tmp_path / "m"),
                 "--fixed-thresholds", "--jerk-lag-s", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "--jerk-lag-s" in err and "--fixed-thresholds" in err
    assert not (tmp_path / "m").exists()
    assert main(["train", "--data", str(data_dir), "--out", str(tmp_path / "n"),
                 "--jerk-reference-pct", "101"]) == 2
    assert "--jerk-reference-pct" in capsys.readouterr().err
