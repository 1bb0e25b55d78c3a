"""A campaign's runs as a Parquet dataset: one row per run, written as its batches complete.

``raccon simulate --out DIR`` writes ``DIR/runs/part-NNNNN.parquet``, one file per batch
(``NNNNN`` is the batch's number: the benign runs' batches come first, then the attacked
runs', whatever order the workers finish them in; how runs fall into batches depends on the
number of workers, so sort by ``run`` for the campaign's order). A row is one run, its
metrics flattened (``thw.min_s``, ``messages.rejected``), beside ``run`` (its index in the
campaign),
``seed``, ``env``, ``attack``, ``strategy`` and ``attack_spec`` (the attack's full spec as
JSON, null for the benign run), so every row says how to drive it again. Every file has the
same schema, so any Parquet reader takes the folder::

    import pyarrow.dataset as ds
    runs = ds.dataset("DIR/runs").to_table().to_pandas()   # or duckdb, polars.scan_parquet

The dataset is written into ``runs.partial`` and put in place of ``runs`` once complete, so
an interrupted campaign leaves the previous complete dataset (if any) in place; a ``runs``
folder that holds anything but part files is never replaced (the campaign is refused first).
"""

from __future__ import annotations

import json
import math
import re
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
            out[name] = json.dumps(jsonable(value))
        else:
            out[name] = jsonable(value)
    return out


def jsonable(x: Any) -> Any:
    """``x`` in plain Python for JSON and Arrow: numpy scalars as Python's, non-finite
    floats as None, mappings and sequences element by element."""
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


class DatasetError(ValueError):
    """A folder in the way of a dataset that is not one raccon wrote."""


def _is_dataset(path: Path) -> bool:
    """Whether ``path`` holds nothing but a dataset's part files (so it may be replaced)."""
    return path.is_dir() and all(p.is_file() and _PART.fullmatch(p.name)
                                 for p in path.iterdir())


class RunsWriter:
    """Writes a campaign's runs batch by batch into ``out_dir/runs`` (see the module).

    A ``runs`` (or ``runs.partial``) folder already there is replaced only if it holds
    nothing but part files, a dataset of an earlier campaign; anything else there is refused
    before the campaign drives, so nothing stored is lost.
    """

    def __init__(self, out_dir: Path) -> None:
        self.check(out_dir)
        self.final = out_dir / DIR_NAME
        self.partial = out_dir / f"{DIR_NAME}.partial"
        self.old = out_dir / f"{DIR_NAME}.old"
        if self.old.exists() and not self.final.exists():  # a swap cut short: put it back
            self.old.rename(self.final)
        if self.partial.exists():  # an earlier interrupted campaign's
            shutil.rmtree(self.partial)
        self.partial.mkdir(parents=True)
        self.rows = 0

    @staticmethod
    def check(out_dir: Path) -> None:
        """Refuse ``out_dir`` if a folder the dataset would replace holds anything else."""
        for name in (DIR_NAME, f"{DIR_NAME}.partial", f"{DIR_NAME}.old"):
            path = out_dir / name
            if path.exists() and not _is_dataset(path):
                raise DatasetError(f"--out: {path} exists and is not a runs dataset (a file, "
                                   "or a folder of other files); a campaign writes its runs "
                                   "there, so give another --out or move it")

    def write(self, batch: int, runs: list[dict[str, Any]], indices: list[int],
              specs: list[str | None]) -> None:
        """The runs of batch ``batch`` (their campaign ``indices`` and attack ``specs``)."""
        import pyarrow.parquet as pq

        rows = [{"run": i, **flatten_run(r), "attack_spec": spec}
                for i, r, spec in zip(indices, runs, specs, strict=True)]
        names = list(dict.fromkeys(k for row in rows for k in row))  # a benign run has fewer
        table = _table({k: [row.get(k) for row in rows] for k in names})
        pq.write_table(table, self.partial / f"part-{batch:05d}.parquet")
        self.rows += len(rows)

    def finish(self) -> Path:
        """Give every file the dataset's one schema, then put it in place of ``runs``."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        files = sorted(self.partial.glob("part-*.parquet"))
        schemas = [pq.read_schema(f) for f in files]
        if schemas:
            common = _common_schema(schemas)
            for path, schema in zip(files, schemas, strict=True):
                if schema.equals(common):
                    continue
                table = pq.read_table(path)
                table = table.drop_columns([n for n in table.column_names
                                            if n not in common.names])
                for field in common:
                    if field.name not in table.column_names:
                        table = table.append_column(field.name,
                                                    pa.nulls(len(table), field.type))
                pq.write_table(_cast(table.select(common.names), common), path)
        # the swap: the earlier dataset aside, the new one in, then the earlier one deleted
        if self.old.exists():
            shutil.rmtree(self.old)
        if self.final.exists():
            self.final.rename(self.old)
        self.partial.rename(self.final)
        if self.old.exists():
            shutil.rmtree(self.old)
        return self.final


_PART = re.compile(r"part-\d{5,}\.parquet")


def _table(columns: dict[str, list[Any]]) -> Any:
    """A table of ``columns``; a column whose values no one Arrow type holds (``[1, True]``,
    a number here and a text there) is stored as JSON text, not refused."""
    import pyarrow as pa

    arrays = {}
    for name, values in columns.items():
        try:
            arrays[name] = pa.array(values)
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            arrays[name] = pa.array([_text(v) for v in values], pa.string())
    return pa.table(arrays)


def _text(v: Any) -> str | None:
    """A value of a text column: text as it is, anything else as JSON."""
    return v if v is None or isinstance(v, str) else json.dumps(v)


def _common_schema(schemas: list[Any]) -> Any:
    """One schema for every batch: a column null in one batch (no collision there) takes
    its type from the others, integers meet floats as floats, and a column whose batches
    disagree otherwise (a number in one, text in another) becomes text; a benign run's null
    ``thw_attack`` gives way to the attacked runs' ``thw_attack.*``."""
    import pyarrow as pa

    types: dict[str, list[Any]] = {}
    for schema in schemas:
        for field in schema:
            types.setdefault(field.name, []).append(field.type)
    parents = {n[:i] for n in types for i, c in enumerate(n) if c == "."}
    fields = []
    for name, ts in types.items():
        if name in parents:
            continue
        try:
            common = pa.unify_schemas([pa.schema([(name, t)]) for t in ts],
                                      promote_options="permissive").field(name).type
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            common = pa.string()
        if pa.types.is_null(common):  # null in every batch: the spec is text, the rest numbers
            common = pa.string() if name == "attack_spec" else pa.float64()
        fields.append(pa.field(name, common))
    return pa.schema(fields)


def _cast(table: Any, schema: Any) -> Any:
    """``table`` cast to ``schema``; a column bound for text that is not text becomes JSON."""
    import pyarrow as pa

    cols = []
    for field in schema:
        col = table.column(field.name)
        if pa.types.is_string(field.type) and not pa.types.is_string(col.type):
            col = pa.array([_text(v) for v in col.to_pylist()], pa.string())
        cols.append(col.cast(field.type))
    return pa.table(cols, schema=schema)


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


def read_runs(path: Path) -> Any:
    """The dataset at ``path`` (a campaign's ``runs`` folder) as a pyarrow Table."""
    import pyarrow.dataset as ds

    return ds.dataset(path, format="parquet").to_table()
