"""A campaign's runs as a Parquet dataset: one row per run, written as its batches complete.

``raccon simulate --out DIR`` writes ``DIR/runs/part-NNNNN.parquet``, one file per batch
(``NNNNN`` is the batch's place in the campaign, so the files sort in the campaign's order
whatever order the workers finish them in). A row is one run, its metrics flattened
(``thw.min_s``, ``messages.rejected``), beside ``run`` (its index in the campaign),
``seed``, ``env``, ``attack``, ``strategy`` and ``attack_spec`` (the attack's full spec as
JSON, null for the benign run), so every row says how to drive it again. Every file has the
same schema, so any Parquet reader takes the folder::

    import pyarrow.dataset as ds
    runs = ds.dataset("DIR/runs").to_table().to_pandas()   # or duckdb, polars.scan_parquet

The dataset is written into ``runs.partial`` and moved to ``runs`` once complete, so an
interrupted campaign leaves the previous complete dataset (if any) in place.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

DIR_NAME = "runs"
"""The dataset's folder inside a campaign's ``--out``."""


def flatten_run(run: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``run`` with nested dicts flattened to dotted keys (``thw.min_s``); lists (a string's
    per-follower values) become JSON text, non-finite floats null."""
    out: dict[str, Any] = {}
    for key, value in run.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_run(value, f"{name}."))
        elif isinstance(value, list | tuple):
            out[name] = json.dumps(_plain(value))
        else:
            out[name] = _plain(value)
    return out


def _plain(x: Any) -> Any:
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class RunsWriter:
    """Writes a campaign's runs batch by batch into ``out_dir/runs`` (see the module)."""

    def __init__(self, out_dir: Path) -> None:
        self.final = out_dir / DIR_NAME
        self.partial = out_dir / f"{DIR_NAME}.partial"
        if self.partial.exists():  # an earlier interrupted campaign's
            shutil.rmtree(self.partial)
        self.partial.mkdir(parents=True)
        self.rows = 0

    def write(self, batch: int, runs: list[dict[str, Any]], indices: list[int],
              specs: list[str | None]) -> None:
        """The runs of batch ``batch`` (their campaign ``indices`` and attack ``specs``)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        rows = [{"run": i, **flatten_run(r), "attack_spec": spec}
                for i, r, spec in zip(indices, runs, specs, strict=True)]
        names = list(dict.fromkeys(k for row in rows for k in row))  # a benign run has fewer
        table = pa.table({k: pa.array([row.get(k) for row in rows]) for k in names})
        pq.write_table(table, self.partial / f"part-{batch:05d}.parquet")
        self.rows += len(rows)

    def finish(self) -> Path:
        """Give every file the dataset's one schema, then move it to ``runs``."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = sorted(self.partial.glob("part-*.parquet"))
        schemas = [pq.read_schema(f) for f in files]
        if schemas:
            # a column null in one batch (no collision there) takes its type from the others
            common = pa.unify_schemas(schemas, promote_options="permissive")
            # a benign run's null ``thw_attack`` is the attacked runs' ``thw_attack.*``
            parents = {n[:i] for n in common.names for i, c in enumerate(n) if c == "."}
            common = pa.schema([_typed(f) for f in common if f.name not in parents])
            for path, schema in zip(files, schemas, strict=True):
                if schema.equals(common):
                    continue
                table = pq.read_table(path)
                table = table.drop_columns([n for n in table.column_names if n in parents])
                for field in common:
                    if field.name not in table.column_names:
                        table = table.append_column(field.name,
                                                    pa.nulls(len(table), field.type))
                pq.write_table(table.select(common.names).cast(common), path)
        if self.final.exists():
            shutil.rmtree(self.final)
        self.partial.rename(self.final)
        return self.final


def write_runs(out_dir: Path, batches: Iterable[list[dict[str, Any]]],
               spec_of: Callable[[dict[str, Any]], str | None]) -> Path:
    """A dataset of runs already in memory (``raccon evaluate``'s), one file per batch, the
    runs numbered in order; ``spec_of(run)`` is the run's attack spec (JSON) or None."""
    writer = RunsWriter(out_dir)
    start = 0
    for b, runs in enumerate(batches):
        writer.write(b, runs, list(range(start, start + len(runs))), [spec_of(r) for r in runs])
        start += len(runs)
    return writer.finish()


def _typed(field: Any) -> Any:
    import pyarrow as pa

    return field.with_type(pa.float64()) if pa.types.is_null(field.type) else field


def read_runs(path: Path) -> Any:
    """The dataset at ``path`` (a campaign's ``runs`` folder) as a pyarrow Table."""
    import pyarrow.dataset as ds

    return ds.dataset(path, format="parquet").to_table()
