"""The benign data set (paper section V-A): CACC driving in each environment, as Parquet.

``raccon data build`` simulates benign CACC behind the embedded leader in every requested
environment and writes one Parquet file per environment with the columns of
:data:`SCHEMA`, plus ``manifest.json``.

Splits are made of contiguous time blocks (``block_s`` seconds, 30 by default), never of
random rows, which would leak neighbouring, nearly identical samples between train and test:
20 % of the blocks are ``test`` (the paper's 80/20), 10 % ``val`` (taken out of the training
part, for threshold calibration) and the rest ``train``. The first ``guard_s`` seconds of a
block that follows a block of another split are marked ``guard`` and belong to no split.

The manifest records the blocks, seeds, world parameters, package version, schema and a
SHA-256 content hash over the files, so later steps can name exactly what they trained on.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

import raccon
from raccon.world import layout as lay
from raccon.world.config import WorldConfig
from raccon.world.environments import Environment
from raccon.world.executor import RayShards, Shards, shards
from raccon.world.simulation import Scenario, simulate
from raccon.world.strategies import make_strategy

SCHEMA_VERSION = "raccon.dataset/1"

#: column -> (arrow type, description with units)
SCHEMA: dict[str, tuple[pa.DataType, str]] = {
    "env": (pa.string(), "environment name, terrain-time-weather"),
    "env_index": (pa.int16(), "environment index 0-23"),
    "time_s": (pa.float64(), "time since the start of the drive (s)"),
    "block": (pa.int32(), "index of the contiguous time block"),
    "split": (pa.string(), "train, val, test or guard"),
    # COMP inputs (what the ego's controller sees)
    "v2v_accel_mps2": (pa.float32(), "COMP input: held V2V acceleration of the preceding vehicle"),
    "speed_p_mps": (pa.float32(), "COMP input: radar speed of the preceding vehicle"),
    "speed_e_mps": (pa.float32(), "COMP input: ego speed from on-board sensors"),
    "gap_m": (pa.float32(), "COMP input: radar gap"),
    "accel_e_mps2": (pa.float32(), "ego acceleration from the IMU (noisy)"),
    "v2v_age_s": (pa.float32(), "age of the held V2V message"),
    "no_comm": (pa.bool_(), "no fresh V2V message is held"),
    "radar_new": (pa.bool_(), "the radar delivered a new sample this step"),
    "v2v_seq": (pa.int64(), "sequence number of the held V2V message (0: none yet)"),
    # COMP output and the ego's response
    "comp_accel_mps2": (pa.float32(), "COMP output: desired ego acceleration"),
    "response_accel_mps2": (pa.float32(), "actual ego acceleration after the ACM"),
    # ground truth
    "gap_true_m": (pa.float32(), "true gap"),
    "speed_p_true_mps": (pa.float32(), "true preceding speed"),
    "accel_p_true_mps2": (pa.float32(), "true preceding acceleration"),
    "speed_e_true_mps": (pa.float32(), "true ego speed"),
}

_FROM_TRACE = {
    "time_s": lay.T_T, "v2v_accel_mps2": lay.T_V2V_A, "speed_p_mps": lay.T_VP_MEAS,
    "speed_e_mps": lay.T_VE_MEAS, "gap_m": lay.T_GAP_MEAS, "accel_e_mps2": lay.T_AE_MEAS,
    "v2v_age_s": lay.T_V2V_AGE, "comp_accel_mps2": lay.T_A_DES,
    "response_accel_mps2": lay.T_AE, "gap_true_m": lay.T_GAP_TRUE,
    "speed_p_true_mps": lay.T_VP_TRUE, "accel_p_true_mps2": lay.T_AP_TRUE,
    "speed_e_true_mps": lay.T_VE,
}


def arrow_schema() -> pa.Schema:
    return pa.schema([pa.field(name, typ, metadata={"description": desc})
                      for name, (typ, desc) in SCHEMA.items()])


def assign_blocks(n_blocks: int, rng: np.random.Generator, test_frac: float = 0.2,
                  val_frac: float = 0.1) -> list[str]:
    """Split labels for ``n_blocks`` contiguous blocks (at least one train block)."""
    if n_blocks < 1:
        raise ValueError("need at least one block")
    n_test = int(round(test_frac * n_blocks))
    n_val = int(round(val_frac * n_blocks))
    if n_blocks >= 3:
        n_test, n_val = max(1, n_test), max(1, n_val)
    n_test = min(n_test, max(0, n_blocks - 1))
    n_val = min(n_val, max(0, n_blocks - 1 - n_test))
    order = rng.permutation(n_blocks)
    labels = ["train"] * n_blocks
    for i in order[:n_test]:
        labels[i] = "test"
    for i in order[n_test:n_test + n_val]:
        labels[i] = "val"
    return labels


#: most worlds a data set mixes
MAX_WORLDS = 64
#: a later world's message numbers start this far on
SEQ_STRIDE = 10**9
#: after a change of world, this long is guard (training replays each world's drive on its
#: own, its radar filter starting afresh and converging)
SEGMENT_GUARD_S = 3.0


def world_mix(n: int, seed: int, base: WorldConfig) -> list[WorldConfig]:
    """``n`` worlds drawn around ``base`` (seeded): actuator lag uniform in 0.1-0.6 s; a mass
    and a drag area +-20 % that the ACM's feed-forward does not know (it keeps ``base``'s);
    every sensor noise times a factor log-uniform in 0.5-2; a radar range bias of +-0.5 m and
    range-rate bias of +-0.1 m/s; a reported-acceleration bias of +-0.3 m/s^2 (a road grade
    of 3 %, or a sender's accelerometer off by as much). Every second draw puts the ego
    third in a string of three, behind a naive-CACC follower instead of the leader: in a
    platoon the vehicle ahead is itself a CACC car, whose acceleration (lagged, following
    its own predecessor) a detector trained behind leaders alone takes for an attack more
    often."""
    from raccon.world.config import WorldVariant

    rng = np.random.default_rng(np.random.SeedSequence([seed, 11]))
    veh = base.vehicle
    out = []
    for k in range(n):
        v = WorldVariant(
            name=f"mix-{k}", noise_factor=float(np.exp(rng.uniform(np.log(0.5), np.log(2.0)))),
            vehicle={"lag_s": float(rng.uniform(0.1, 0.6)),
                     "mass_kg": float(veh.mass_kg * rng.uniform(0.8, 1.2)),
                     "controller_mass_kg": veh.controller_mass,
                     "cda_m2": float(veh.cda_m2 * rng.uniform(0.8, 1.2)),
                     "controller_cda_m2": veh.controller_cda},
            sensors={"gap_offset_m": float(rng.uniform(-0.5, 0.5)),
                     "speed_offset_mps": float(rng.uniform(-0.1, 0.1)),
                     "reported_accel_offset_mps2": float(rng.uniform(-0.3, 0.3))})
        w = v.apply(base)
        if k % 2 == 1:  # the ego third in a string of three
            w = WorldConfig.model_validate({**w.model_dump(), "platoon_size": 3,
                                            "ego_index": 2})
        out.append(w)
    return out


def _drive_worlds(envs: Sequence[Environment], mix: Sequence[WorldConfig], seed: int,
                  seg_s: float, progress: Callable[[int, int], None]) -> list[np.ndarray]:
    """Each environment's trace: one segment of ``seg_s`` per world, times running on."""
    parts: list[list[np.ndarray]] = [[] for _ in envs]
    for k, w in enumerate(mix):
        # world 0 keeps the data set's seed (one world: the data set of before); the others
        # draw their own leaders (a seed of their own, never a small integer)
        s = seed
        if k > 0:
            s = int(np.random.SeedSequence([seed, k, 7]).generate_state(1, np.uint64)[0] >> 2)

        def _p(done: int, n: int, _k: int = k) -> None:
            progress(_k * n + done, n * len(mix))

        res = simulate([Scenario(e, None, s) for e in envs], make_strategy("naive_cacc"),
                       w, seg_s, record_traces=True, trace_dt_s=w.dt_s, progress=_p)
        for b in range(len(envs)):
            tr = res.trace(b).copy()
            tr[:, lay.T_T] += k * seg_s
            seq = tr[:, lay.T_HELD_SEQ]  # message numbers stay unique in the file
            tr[:, lay.T_HELD_SEQ] = np.where(seq > 0, seq + k * SEQ_STRIDE, seq)
            parts[b].append(tr)
    return [np.concatenate(p) for p in parts]


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class _Job:
    """What every chunk of environments shares (a worker's task carries it)."""

    out_dir: Path
    mix: tuple[WorldConfig, ...]
    seed: int
    seg_s: float
    block_s: float
    guard_s: float


def _write_chunk(chunk: Sequence[Environment], job: _Job,
                 progress: Callable[[int, int], None] | None
                 ) -> tuple[dict[str, Any], dict[str, list[str]]]:
    """Drive the environments of ``chunk`` and write their files: the manifest's entries
    for them (``files``, ``blocks``). The same bytes in any process."""
    out_dir, mix, seed, seg_s = job.out_dir, job.mix, job.seed, job.seg_s
    block_s, guard_s = job.block_s, job.guard_s
    files: dict[str, Any] = {}
    blocks: dict[str, list[str]] = {}
    _p = progress or (lambda done, n: None)
    traces = _drive_worlds(chunk, mix, seed, seg_s, _p)
    for b, env in enumerate(chunk):
        tr = traces[b]
        t = tr[:, lay.T_T].astype(np.float64)
        block = np.floor(t / block_s + 1e-9).astype(np.int32)
        n_blocks = int(block.max()) + 1
        labels = assign_blocks(n_blocks, np.random.default_rng(
            np.random.SeedSequence([seed, env.index, 3])))
        split = np.array(labels, dtype=object)[block]
        in_block = t - block * block_s
        changed = np.array([i > 0 and labels[i] != labels[i - 1] for i in range(n_blocks)])
        split[(in_block < guard_s) & changed[block]] = "guard"
        if len(mix) > 1:  # a new world: a new drive, whose filter starts afresh
            split[(np.mod(t + 1e-9, seg_s) < SEGMENT_GUARD_S) & (t >= seg_s - 1e-9)] = "guard"
        cols: dict[str, Any] = {
            "env": pa.array([env.name] * len(t), pa.string()),
            "env_index": pa.array(np.full(len(t), env.index, np.int16)),
            "block": pa.array(block),
            "split": pa.array(split.tolist(), pa.string()),
            "no_comm": pa.array(tr[:, lay.T_NO_COMM] > 0.5),
            "radar_new": pa.array(tr[:, lay.T_RADAR_NEW] > 0.5),
            "v2v_seq": pa.array(tr[:, lay.T_HELD_SEQ].astype(np.int64)),
        }
        for name, col in _FROM_TRACE.items():
            typ = SCHEMA[name][0]
            cols[name] = pa.array(tr[:, col].astype(np.float64 if typ == pa.float64()
                                                    else np.float32))
        table = pa.table({name: cols[name] for name in SCHEMA}, schema=arrow_schema())
        rel = f"data/{env.name}.parquet"
        pq.write_table(table, out_dir / rel, compression="zstd")
        files[rel] = {"rows": table.num_rows, "sha256": _file_sha256(out_dir / rel)}
        blocks[env.name] = labels
    return files, blocks


def build_dataset(
    out_dir: Path,
    envs: Sequence[Environment],
    minutes: float = 15.0,
    seed: int = 0,
    world: WorldConfig | None = None,
    block_s: float = 30.0,
    guard_s: float = 2.0,
    progress: Callable[[float], None] | None = None,
    envs_per_batch: int = 6,
    worlds: int = 1,
    workers: int | Shards = 1,
) -> dict[str, Any]:
    """Simulate benign CACC in ``envs`` and write the data set; returns the manifest.

    ``worlds`` > 1 drives each environment in that many worlds, ``minutes / worlds`` each
    (floored to whole blocks; fewer worlds if the drive is too short for a block each):
    ``world`` itself, then draws from :func:`world_mix` (other lags, unknown loads and
    drag, sensor noise and offsets), so that a detector trained on the data meets more than
    one vehicle. The segments follow each other in one file per environment (time goes on);
    the first :data:`SEGMENT_GUARD_S` seconds after a change of world are ``guard`` (training
    replays each world's drive on its own, its radar filter starting afresh), and the
    manifest lists the worlds and their times.
    ``workers`` > 1 (or a local pool) drives and writes the chunks of ``envs_per_batch``
    environments in worker processes (a Ray pool, whose workers may be on other machines,
    is not used): the files are the same, byte for byte.
    """
    world = world or WorldConfig()
    if minutes <= 0:
        raise ValueError("minutes must be positive")
    if block_s <= guard_s or block_s <= 0:
        raise ValueError("block_s must be positive and longer than guard_s")
    if not 1 <= worlds <= MAX_WORLDS:
        raise ValueError(f"worlds: got {worlds!r}; expected 1 to {MAX_WORLDS}")
    # each segment a whole number of blocks, so a block never spans two worlds; a drive too
    # short for that many worlds mixes fewer (one block each, at least one world)
    used = min(worlds, max(1, int(np.floor(minutes * 60.0 / block_s + 1e-9))))
    mix = [world] + world_mix(used - 1, seed, world)
    seg_s = np.floor(minutes * 60.0 / used / block_s + 1e-9) * block_s
    if used == 1:
        seg_s = minutes * 60.0
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "data").mkdir(exist_ok=True)
    files: dict[str, Any] = {}
    blocks: dict[str, list[str]] = {}
    envs = list(envs)
    chunks = [envs[i:i + envs_per_batch] for i in range(0, len(envs), envs_per_batch)]
    job = _Job(out_dir, tuple(mix), seed, seg_s, block_s, guard_s)
    with shards(workers) as pool:
        # a Ray cluster's workers may sit on other machines: the files are written here
        if pool.in_process or len(chunks) <= 1 or isinstance(pool, RayShards):
            # step by step on the progress bar
            def _p(k: int) -> Callable[[int, int], None]:
                def p(done: int, n: int) -> None:
                    if progress is not None:
                        progress((k * envs_per_batch + len(chunks[k]) * done / max(n, 1))
                                 / len(envs))
                return p
            written = [_write_chunk(chunk, job, _p(k)) for k, chunk in enumerate(chunks)]
        else:  # a chunk of environments per task, each file written by its worker
            written = pool.each(_write_chunk, chunks, job, None, progress=progress,
                                weights=[len(c) for c in chunks])
    for chunk_files, chunk_blocks in written:  # in the order of the environments
        files.update(chunk_files)
        blocks.update(chunk_blocks)
    content = hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "raccon_version": raccon.__version__,
        "content_sha256": content,
        "seed": seed,
        "minutes": minutes,
        "driven_s_per_env": seg_s * len(mix),  # whole blocks per world when mixing
        "worlds_requested": worlds,
        "block_s": block_s,
        "guard_s": guard_s,
        "split_fractions": {"test": 0.2, "val": 0.1, "train": 0.7},
        "strategy": "naive_cacc",
        "world": world.model_dump(),
        "worlds": [{"start_s": k * seg_s, "duration_s": seg_s, "world": w.model_dump()}
                   for k, w in enumerate(mix)] if len(mix) > 1 else None,
        "environments": [e.describe() for e in envs],
        "files": files,
        "blocks": blocks,
        "columns": {name: desc for name, (_, desc) in SCHEMA.items()},
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest


def load_manifest(data_dir: Path) -> dict[str, Any]:
    """Read and check a data set's manifest (schema version, files present, hashes)."""
    path = data_dir / "manifest.json"
    if not path.is_file():
        raise ValueError(f"{data_dir} is not a raccon data set: no manifest.json")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is corrupt: {err}") from None
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise ValueError(f"{path}: schema {manifest.get('schema_version')!r}, expected "
                         f"{SCHEMA_VERSION!r}")
    for rel, meta in manifest["files"].items():
        f = data_dir / rel
        if not f.is_file():
            raise ValueError(f"data set {data_dir} is missing {rel}")
        if _file_sha256(f) != meta["sha256"]:
            raise ValueError(f"data set file {f} does not match its manifest hash")
    return manifest


def read_split(data_dir: Path, split: str, envs: Sequence[str] | None = None) -> pa.Table:
    """Rows of one split (``train``, ``val``, ``test``) across the data set's environments."""
    manifest = load_manifest(data_dir)
    tables = []
    for rel in manifest["files"]:
        env = Path(rel).stem
        if envs is not None and env not in envs:
            continue
        t = pq.read_table(data_dir / rel)
        mask = pc.equal(t["split"], split)
        tables.append(t.filter(mask))
    if not tables:
        raise ValueError(f"no data for split {split!r} in {data_dir}")
    return pa.concat_tables(tables)
