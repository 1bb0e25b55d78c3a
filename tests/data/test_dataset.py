"""The benign data set: schema, contiguous-block splits, manifest and hashes."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from raccon.data.dataset import SCHEMA, assign_blocks, build_dataset, load_manifest, read_split
from raccon.world.environments import parse_env_list


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    envs = parse_env_list("highway-day-clear,city-night-snowy")
    manifest = build_dataset(out, envs, minutes=5.0, seed=4)
    return out, manifest


def test_files_follow_the_schema(dataset) -> None:
    out, manifest = dataset
    assert set(manifest["files"]) == {"data/highway-day-clear.parquet",
                                      "data/city-night-snowy.parquet"}
    t = pq.read_table(out / "data/highway-day-clear.parquet")
    assert t.column_names == list(SCHEMA)
    assert t.num_rows == 30000  # 5 min at 100 Hz
    time_s = t["time_s"].to_numpy()
    np.testing.assert_allclose(np.diff(time_s), 0.01, atol=1e-9)
    # the COMP output is what the CACC law gives on the logged inputs (before limits)
    comp = t["comp_accel_mps2"].to_numpy()
    assert np.isfinite(comp).all() and comp.max() <= 2.5 + 1e-6


def test_splits_are_contiguous_blocks_with_the_paper_fractions(dataset) -> None:
    out, manifest = dataset
    labels = manifest["blocks"]["highway-day-clear"]
    assert len(labels) == 10  # 300 s / 30 s
    assert labels.count("test") == 2 and labels.count("val") == 1
    t = pq.read_table(out / "data/highway-day-clear.parquet", columns=["block", "split", "time_s"])
    block = t["block"].to_numpy()
    split = np.asarray(t["split"].to_pylist())
    time_s = t["time_s"].to_numpy()
    for b in np.unique(block):
        splits = set(split[block == b]) - {"guard"}
        assert splits == {labels[b]}
    guard = split == "guard"
    assert guard.any() and (time_s[guard] % 30.0 < 2.0 + 1e-6).all()


def test_manifest_records_provenance_and_detects_tampering(dataset) -> None:
    out, manifest = dataset
    assert manifest["seed"] == 4 and manifest["world"]["vehicle"]["lag_s"] == 0.3
    assert len(manifest["content_sha256"]) == 64
    load_manifest(out)  # intact
    train = read_split(out, "train")
    assert set(train["split"].to_pylist()) == {"train"}
    target = out / "data/city-night-snowy.parquet"
    data = target.read_bytes()
    try:
        target.write_bytes(data[:-10] + b"0123456789")
        with pytest.raises(ValueError, match="does not match its manifest hash"):
            load_manifest(out)
    finally:
        target.write_bytes(data)


def test_build_is_reproducible_whatever_the_workers(tmp_path, dataset) -> None:
    """Again, each environment now its own task of two worker processes: the same files,
    byte for byte (the manifest's content hash is over their hashes)."""
    from raccon.world.executor import Shards

    _, manifest = dataset
    with Shards(2) as pool:
        again = build_dataset(tmp_path, parse_env_list("highway-day-clear,city-night-snowy"),
                              minutes=5.0, seed=4, envs_per_batch=1, workers=pool)
        assert pool._pool is not None  # the workers wrote them
    assert again["files"] == manifest["files"]
    assert again["content_sha256"] == manifest["content_sha256"]
    assert again["blocks"] == manifest["blocks"]


def test_assign_blocks_keeps_a_training_block() -> None:
    rng = np.random.default_rng(0)
    assert assign_blocks(1, rng) == ["train"]
    labels = assign_blocks(2, rng)
    assert "train" in labels
    with pytest.raises(ValueError):
        assign_blocks(0, rng)


def test_corrupt_manifest_is_reported(tmp_path) -> None:
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"schema_version": "other"}))
    with pytest.raises(ValueError, match="schema"):
        load_manifest(tmp_path)


def test_a_world_mix_drives_each_environment_in_several_worlds(tmp_path) -> None:
    """``worlds=3``: the given world, then two seeded draws (another lag, load, drag,
    noise, offsets), a whole number of blocks each; after each change 3 s of guard; message
    numbers stay unique; the manifest says which world drove when; reproducible."""
    from raccon.data.dataset import SEGMENT_GUARD_S, world_mix
    from raccon.world.config import WorldConfig

    envs = parse_env_list("highway-day-clear")
    m = build_dataset(tmp_path / "a", envs, minutes=3.0, seed=4, worlds=3)
    assert [w["start_s"] for w in m["worlds"]] == [0.0, 60.0, 120.0]
    assert m["worlds"][0]["world"] == WorldConfig().model_dump()
    drawn = [WorldConfig.model_validate(w["world"]) for w in m["worlds"][1:]]
    assert drawn == world_mix(2, 4, WorldConfig())
    assert all(0.1 <= w.vehicle.lag_s <= 0.6 and w.vehicle.controller_mass == 1500
               for w in drawn)
    assert len({w.vehicle.lag_s for w in drawn}) == 2
    # every second draw: the ego third in a string of three, behind a naive-CACC follower
    assert [(w.platoon_size, w.ego) for w in drawn] == [(2, 1), (3, 2)]
    mix = world_mix(4, 4, WorldConfig(platoon_size=5))
    assert [(w.platoon_size, w.ego) for w in mix] == [(5, 1), (3, 2), (5, 1), (3, 2)]
    t = pq.read_table(tmp_path / "a" / "data" / "highway-day-clear.parquet")
    time_s = t["time_s"].to_numpy()
    split = np.array(t["split"].to_pylist())
    assert np.all(np.diff(time_s) > 0) and time_s[-1] > 179.0
    for start in (60.0, 120.0):
        after = (time_s >= start) & (time_s < start + SEGMENT_GUARD_S)
        assert after.any() and np.all(split[after] == "guard")
    seq = t["v2v_seq"].to_numpy()
    for k in range(3):  # world k's messages are numbered k * 1e9 + its own number
        mine = seq[(time_s >= 60 * k) & (time_s < 60 * (k + 1)) & (seq > 0)]
        assert mine.size and np.all(mine // 10**9 == k)
    again = build_dataset(tmp_path / "b", envs, minutes=3.0, seed=4, worlds=3)
    assert again["content_sha256"] == m["content_sha256"]
    short = build_dataset(tmp_path / "d", envs, minutes=1.0, seed=4, worlds=8)
    assert len(short["worlds"]) == 2 and short["driven_s_per_env"] == 60.0  # a block each
    with pytest.raises(ValueError, match="worlds: got 0; expected 1 to 64"):
        build_dataset(tmp_path / "c", envs, minutes=3.0, worlds=0)
