"""Derive the packaged real-data subsets in ``src/raccon/data/real/`` from the full sets.

Usage (from the repository root, with the project installed)::

    python tools/make_real_subsets.py             # ../shared/data/real -> src/raccon/data/real
    python tools/make_real_subsets.py --real DIR --out DIR
    python tools/make_real_subsets.py --check     # exit 1 if the shipped files differ

The full sets are decoded with the very functions the package uses at run time
(:class:`raccon.world.traces.RealData`), and the records are stored field by field, losslessly
(float64), with :func:`raccon.world.traces.real_subset_arrays`; so a trace loaded from the
packaged subset equals the same trace loaded from the full set, bit for bit. Output is
deterministic: fixed zip timestamps, fixed member order, fixed compression level, and a
``SOURCES.md`` generated from the same inputs (the SHA-256 of every source file and of every
output file). Nothing here runs at run time; the raw files are never copied.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np

from raccon.world.traces import (
    CARMA_SUBSET_FILE,
    CARMA_VEHICLES,
    NGSIM_EXCLUDED_PAIRS,
    NGSIM_FILE,
    NGSIM_SUBSET_FILE,
    REAL_SUBSET_FORMAT,
    RealData,
    real_subset_arrays,
)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_REAL = REPO.parent / "shared" / "data" / "real"
DEFAULT_OUT = REPO / "src" / "raccon" / "data" / "real"
SCRIPT = "tools/make_real_subsets.py"
ZIP_TIME = (1980, 1, 1, 0, 0, 0)
LIMIT_BYTES = 2_000_000

CARMA_CITATION = (
    "US DOT / FHWA CARMA test and evaluation at the Aberdeen Test Center (closed track, "
    "highway speeds); Tiernan et al. 2019, \"CARMA Testing and Evaluation of Research Mobility "
    "Applications\", doi:10.21949/1503647. Files taken from the public repository "
    "licit-lab/vrt_analysis (data/raw/carma/), unmodified."
)
NGSIM_CITATION = (
    "US DOT / FHWA NGSIM, I-80 Emeryville CA, 2005 (5:00-5:15 pm). Extract from the public "
    "repository DongChen06/NGSIM_DATA_PROCESSING (output/lane_{1..4}.mat), converted to one "
    ".npz."
)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An ``.npz`` (readable by ``numpy.load``) whose bytes depend on the arrays only."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for key, value in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(value, order="C"), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.create_system = 3
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue(), compresslevel=9)
    return buf.getvalue()


def _json_array(obj: object) -> np.ndarray:
    return np.asarray(json.dumps(obj, sort_keys=True, separators=(",", ":")))


def derive(real: Path) -> tuple[dict[str, bytes], dict[str, object]]:
    """The output files (name -> bytes) and the facts ``SOURCES.md`` reports."""
    data = RealData(real)
    runs = data.carma_runs()
    if not runs or not data.has_ngsim():
        raise SystemExit(f"{real}: expected carma/data*.csv and ngsim-i80/{NGSIM_FILE}")
    carma_sources = {f"carma/data{r}.csv": (real / "carma" / f"data{r}.csv") for r in runs}
    ngsim_sources = {f"ngsim-i80/{NGSIM_FILE}": real / "ngsim-i80" / NGSIM_FILE}
    hashes = {
        name: (sha256(path.read_bytes()), path.stat().st_size)
        for name, path in {**carma_sources, **ngsim_sources}.items()
    }
    arrays = real_subset_arrays(data)
    common = {"format": REAL_SUBSET_FORMAT, "derived_by": SCRIPT}
    arrays[CARMA_SUBSET_FILE]["provenance"] = _json_array({
        **common,
        "citation": CARMA_CITATION,
        "sources": {n: hashes[n][0] for n in carma_sources},
    })
    arrays[NGSIM_SUBSET_FILE]["provenance"] = _json_array({
        **common,
        "citation": NGSIM_CITATION,
        "sources": {n: hashes[n][0] for n in ngsim_sources},
        "excluded_pairs": [list(p) for p in NGSIM_EXCLUDED_PAIRS],
    })
    files = {name: npz_bytes(arrs) for name, arrs in arrays.items()}
    facts: dict[str, object] = {
        "hashes": hashes,
        "runs": runs,
        "carma_rows": {r: int(data.carma(r).time_s.size) for r in runs},
        "lanes": data.ngsim_lanes(),
        "ngsim_steps": {ln: int(data.ngsim(ln).speed_mps.shape[1]) for ln in data.ngsim_lanes()},
        "ngsim_ids": {ln: [int(i) for i in data.ngsim(ln).vehicle_ids]
                      for ln in data.ngsim_lanes()},
        "shared_sources_md": ((sha256((real / "SOURCES.md").read_bytes()),
                               (real / "SOURCES.md").stat().st_size)
                              if (real / "SOURCES.md").is_file() else None),
    }
    return files, facts


def _para(text: str, indent: str = "") -> list[str]:
    first = "- " if indent else ""
    return textwrap.wrap(" ".join(text.split()), width=92, initial_indent=first,
                         subsequent_indent=indent, break_on_hyphens=False,
                         break_long_words=False)


def sources_md(files: dict[str, bytes], facts: dict[str, object]) -> str:
    hashes: dict[str, tuple[str, int]] = facts["hashes"]  # type: ignore[assignment]
    runs: list[int] = facts["runs"]  # type: ignore[assignment]
    carma_rows: dict[int, int] = facts["carma_rows"]  # type: ignore[assignment]
    lanes: list[int] = facts["lanes"]  # type: ignore[assignment]
    steps: dict[int, int] = facts["ngsim_steps"]  # type: ignore[assignment]
    ids: dict[int, list[int]] = facts["ngsim_ids"]  # type: ignore[assignment]
    shared_md = facts.get("shared_sources_md")
    total = sum(len(b) for b in files.values())
    excluded = "; ".join(f"lane {ln}: {f} follows {p}" for ln, f, p in NGSIM_EXCLUDED_PAIRS)
    item = "  "
    lines = [
        "# Packaged real driving data (derived subsets, for validation only)",
        "",
        *_para(
            "Compact subsets of two sets of real, recorded leader/follower driving, so that "
            "`raccon reproduce` runs the data validation of section VI, and `--lead-trace "
            "carma:RUN[:VEHICLE]` and `ngsim:LANE[:ROW]` work, on a fresh machine without "
            "`--real`; `--real DIR` still reads the full sets instead. Both sets are US "
            "government works (generally public domain); cite the originals below. Treat "
            "statistics from them as a check of realism, not as a benchmark."
        ),
        "",
        *_para(
            f"This file and the data files beside it are generated by `{SCRIPT}` (from the "
            f"repository root: `python {SCRIPT} [--real DIR]`; `--check` verifies that the "
            "shipped files are exactly what it derives). The script is deterministic (same "
            "bytes on every run) and is not needed at run time; the raw files are not copied "
            "here."
        ),
        "",
        "## Citations",
        "",
        *_para(f"**CARMA** (`{CARMA_SUBSET_FILE}`): {CARMA_CITATION}", item),
        *_para(f"**NGSIM I-80** (`{NGSIM_SUBSET_FILE}`): {NGSIM_CITATION}", item),
        "",
        "## How they were derived",
        "",
        *_para(
            "Both full sets are decoded by the same code that reads them at run time "
            "(`raccon.world.traces.RealData` with `read_carma_csv` and `read_ngsim_npz`), and "
            "the decoded records are stored field by field as float64, losslessly, one `.npz` "
            "per set (`raccon.world.traces.real_subset_arrays`). A trace, and every statistic "
            "of the validation, is therefore identical from the subset and from the full set: "
            "only columns the project does not use are dropped."
        ),
        "",
        *_para(
            f"`{CARMA_SUBSET_FILE}`: runs {', '.join(map(str, runs))} "
            f"({', '.join(f'run {r}: {carma_rows[r]} rows' for r in runs)}; 10 Hz). Rows "
            "without a finite `Time` are dropped, the rest sorted by `Time` (stable; some "
            "runs log rows out of order), and a repeated time keeps its first row. Per run: "
            "`run{RUN}_time_s` (T,) [s], and (5, T) arrays with one row per vehicle "
            f"({', '.join(CARMA_VEHICLES)}): `run{{RUN}}_speed_mps` "
            "(`*_avg_speed_driven_wheels`, m/s), `run{RUN}_accel_mps2` (`*_acceleration`, "
            "m/s^2, vehicle bus) and `run{RUN}_radar1_m` (`*_radar1`, m: range of radar "
            "track 1, usually but not always the vehicle ahead, so the gap; 0 = no track). "
            "Empty cells stay NaN (the loader bridges runs of them up to 1 s). Dropped: "
            "every other column (`Date`, `Heure`, GPS speeds, ACC and CARMA status, mode "
            "and overrides, speed commands, fuel consumption, radar tracks 7 and 9 of run 5).",
            item,
        ),
        *_para(
            f"`{NGSIM_SUBSET_FILE}`: lanes {', '.join(map(str, lanes))} "
            f"({', '.join(f'lane {ln}: {steps[ln]} steps' for ln in lanes)}; 10 Hz, time "
            "implicit). Per lane, (5, T) arrays where row 4 heads the platoon and row j "
            "follows row j + 1: `lane{LANE}_speed_mps` [m/s], `lane{LANE}_accel_mps2` [m/s^2, "
            "NGSIM v_Acc, clipped at +-3.41 and noisy] and `lane{LANE}_spacing_m` [m, "
            "front-to-front gap of row j to row j + 1; row 4 to the vehicle ahead of the "
            "platoon, 0 = none]; also `lane{LANE}_vehicle_ids` (5,) and `lane{LANE}_frames` "
            "(first, last). Vehicle ids by row: "
            f"{'; '.join(f'lane {ln}: {ids[ln]}' for ln in lanes)}.",
            item,
        ),
        *_para(
            f"Left out, as the source's SOURCES.md says: the pair \"{excluded}\" fails the "
            "d(gap)/dt = v_lead - v_follow check (a cut-in), so its gap is NaN (from the full "
            "set too: the exclusion is made by the shared decoder). Both vehicles' own "
            "trajectories stay: 402 heads lane 2 and is one of the validation's leaders, 419 "
            "precedes 432.",
            item,
        ),
        *_para(
            "Each `.npz` also holds `provenance`: a JSON string with the layout version, the "
            "script, the citation and the SHA-256 of its source files.",
            item,
        ),
        "",
        "## Source files (in `shared/data/real/`)",
        "",
        "| file | bytes | SHA-256 |",
        "|---|---|---|",
        *(f"| {n} | {size} | `{h}` |" for n, (h, size) in hashes.items()),
        *([f"| SOURCES.md | {shared_md[1]} | `{shared_md[0]}` |"]  # type: ignore[index]
          if shared_md else []),
        "",
        "## Files here",
        "",
        "| file | bytes | SHA-256 |",
        "|---|---|---|",
        *(f"| {n} | {len(b)} | `{sha256(b)}` |" for n, b in files.items()),
        "",
        f"Data files: {total} bytes in all ({total / 1e6:.2f} MB; the limit is 2 MB).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--real", type=Path, default=DEFAULT_REAL, help="the full sets")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="where the subset goes")
    ap.add_argument("--check", action="store_true",
                    help="compare with the files in --out instead of writing them")
    args = ap.parse_args(argv)
    files, facts = derive(args.real)
    outputs = {**files, "SOURCES.md": sources_md(files, facts).encode()}
    total = sum(len(b) for name, b in outputs.items())
    if total > LIMIT_BYTES:
        raise SystemExit(f"the subset is {total} bytes, more than {LIMIT_BYTES}")
    if args.check:
        stale = [n for n, b in outputs.items()
                 if not (args.out / n).is_file() or (args.out / n).read_bytes() != b]
        for n in stale:
            print(f"differs: {args.out / n}", file=sys.stderr)
        return 1 if stale else 0
    args.out.mkdir(parents=True, exist_ok=True)
    for name, data in outputs.items():
        (args.out / name).write_bytes(data)
        print(f"{args.out / name}: {len(data)} bytes, sha256 {sha256(data)[:16]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
