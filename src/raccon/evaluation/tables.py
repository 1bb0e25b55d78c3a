"""Result tables in the layout of the paper's Tables V-VII, and detection tables.

:func:`resiliency_table` aggregates run dicts (:mod:`raccon.evaluation.campaign`: keys
``attack``, ``strategy``, ``env``, ``seed``, ``thw``, ``collision``) over environments and seeds
and lays them out like the paper: rows THW < 0.55 s, THW 0.55-0.75 s, THW > 0.75 s and
Collision (Table V) or Max THW (Tables VI, VII); one column group per attack, with sub-columns
RACCON / Degrade ACC / Naive CACC, each with our value and the paper's value side by side.
The paper's values come from a transcription of its tables (``paper-tables.json``; the path is
an argument). Percentages are the mean over runs with the spread (min-max range or standard
deviation) in brackets; collisions are counted ``k/n``.

:func:`detection_table` pools the runs' ``detection`` objects (:mod:`raccon.evaluation.scoring`)
per attack and strategy. :func:`write_table` writes a table as Markdown, CSV and JSON.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from raccon.evaluation.runs_dataset import jsonable
from raccon.evaluation.scoring import pooled_detection

Spread = Literal["minmax", "std"] | None

#: our strategy name -> the paper's column
STRATEGY_COLUMNS: dict[str, str] = {
    "raccon": "RACCON",
    "degrade_acc": "Degrade ACC",
    "naive_cacc": "Naive CACC",
}
#: when the paper's design ran too (``raccon_paper``): it fills the paper's RACCON column,
#: and RACCON v2 (``raccon``, the present defence) stands beside it with no paper values
PAPER_DESIGN_COLUMNS: dict[str, str] = {
    "raccon_paper": "RACCON",
    "degrade_acc": "Degrade ACC",
    "naive_cacc": "Naive CACC",
    "raccon": "RACCON v2",
}


def strategy_columns(runs: Iterable[Mapping[str, Any]]) -> dict[str, str]:
    """The columns for ``runs``: :data:`PAPER_DESIGN_COLUMNS` when the paper's design ran,
    else :data:`STRATEGY_COLUMNS`."""
    ran = any(r.get("strategy") == "raccon_paper" for r in runs)
    return PAPER_DESIGN_COLUMNS if ran else STRATEGY_COLUMNS

#: the paper's row key -> (field of the run's THW summary or "collision", label, unit)
ROW_SOURCES: dict[str, tuple[str, str, str]] = {
    "thw_below_0.55_pct": ("below_pct", "THW < 0.55 s", "%"),
    "thw_0.55_to_0.75_pct": ("band_pct", "THW 0.55-0.75 s", "%"),
    "thw_above_0.75_pct": ("above_pct", "THW > 0.75 s", "%"),
    "collision": ("collision", "Collision", "count"),
    "max_thw_s": ("max_s", "Max THW (s)", "s"),
}

MISSING = "n/a"
PERCENT_DIGITS = 1  # our percentages: one decimal (the paper prints two)


# ------------------------------------------------------------------------ structures
@dataclass
class TableBlock:
    """One Markdown table: ``header`` rows (the first is the Markdown header, later ones are
    rendered as bold sub-header rows) and body ``rows``; every row has the same width."""

    title: str | None
    header: list[list[str]]
    rows: list[list[str]]

    @property
    def shape(self) -> tuple[int, int]:
        """(body rows, columns)."""
        return len(self.rows), len(self.header[0]) if self.header else 0


@dataclass
class Table:
    """A rendered table (``blocks``) and its machine-readable ``records`` (one per cell)."""

    title: str
    blocks: list[TableBlock]
    records: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def to_markdown(self) -> str:
        return render_markdown(self)


@dataclass(frozen=True)
class Stat:
    """Values of one metric over runs (``None`` values left out)."""

    values: tuple[float, ...]
    n_runs: int

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float | None:
        return math.fsum(self.values) / self.n if self.n else None

    @property
    def min(self) -> float | None:
        return min(self.values) if self.n else None

    @property
    def max(self) -> float | None:
        return max(self.values) if self.n else None

    @property
    def std(self) -> float | None:
        if not self.n:
            return None
        m = math.fsum(self.values) / self.n
        return math.sqrt(math.fsum((v - m) ** 2 for v in self.values) / self.n)

    def as_dict(self) -> dict[str, Any]:
        return {"n": self.n, "n_runs": self.n_runs, "mean": self.mean, "min": self.min,
                "max": self.max, "std": self.std}


# ------------------------------------------------------------------------ formatting
def fmt_num(x: float | None, digits: int = 2) -> str:
    """Compact number: at most ``digits`` decimals, trailing zeros dropped (``100``, ``84.5``)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return MISSING
    s = f"{x:.{digits}f}"
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def fmt_stat(stat: Stat, spread: Spread = "minmax", digits: int = 2) -> str:
    """``mean`` with the spread: ``12.3 [10.1-14]`` (min-max) or ``12.3 ±1.2`` (std)."""
    if stat.mean is None:
        return MISSING
    out = fmt_num(stat.mean, digits)
    if stat.n > 1 and spread is not None:
        lo, hi, sd = stat.min, stat.max, stat.std
        assert lo is not None and hi is not None and sd is not None
        if spread == "minmax" and fmt_num(lo, digits) != fmt_num(hi, digits):
            out += f" [{fmt_num(lo, digits)}-{fmt_num(hi, digits)}]"
        elif spread == "std" and fmt_num(sd, digits) != "0":
            out += f" ±{fmt_num(sd, digits)}"
    return out


def _fmt_paper(value: Any, row_key: str) -> str:
    if value is None:
        return MISSING
    if row_key == "collision":
        return "Yes" if value else "No"
    return fmt_num(float(value))


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _markdown_block(block: TableBlock) -> str:
    lines: list[str] = []
    if block.title:
        lines += [f"**{block.title}**", ""]
    if not block.header:
        return "\n".join(lines)
    width = len(block.header[0])
    lines.append("| " + " | ".join(_cell(c) for c in block.header[0]) + " |")
    lines.append("|" + "|".join([":---"] + ["---:"] * (width - 1)) + "|")
    for sub in block.header[1:]:
        lines.append("| " + " | ".join(f"**{_cell(c)}**" if c else "" for c in sub) + " |")
    for row in block.rows:
        lines.append("| " + " | ".join(_cell(c) for c in row) + " |")
    return "\n".join(lines)


def render_markdown(table: Table) -> str:
    """The table as Markdown: a title, then each block (bold block title, a pipe table)."""
    parts = [f"### {table.title}"]
    parts += [_markdown_block(b) for b in table.blocks]
    if table.notes:
        parts.append("\n".join(f"- {n}" for n in table.notes))
    return "\n\n".join(parts) + "\n"


# ------------------------------------------------------------------------ paper values
def load_paper_tables(path: str | Path) -> dict[str, Any]:
    """The ``tables`` mapping of a ``paper-tables.json`` transcription."""
    p = Path(path)
    data = json.loads(p.read_text(encoding="utf-8"))
    tables = data.get("tables") if isinstance(data, dict) else None
    if not isinstance(tables, dict):
        raise ValueError(f"{p}: expected a JSON object with a 'tables' mapping")
    return tables


def _table_id(table: str) -> str:
    t = table.strip()
    if t.lower().startswith("table"):
        t = t[5:].strip()
    return t.upper()


def paper_attack_keys(paper_json: str | Path, table: str) -> list[str]:
    """The attack keys of one of the paper's tables (``"V"``, ``"VI"``, ``"VII"``), in order."""
    spec = load_paper_tables(paper_json)[_table_id(table)]
    return [a["key"] for a in spec["attacks"]]


# ------------------------------------------------------------------------ aggregation
def _metric_value(run: Mapping[str, Any], source: str, thw_key: str) -> float | None:
    if source == "collision":
        c = run.get("collision")
        return None if c is None else float(bool(c))
    thw = run.get(thw_key)
    if not isinstance(thw, Mapping):
        return None
    v = thw.get(source)
    if v is None:
        return None
    fv = float(v)
    return fv if math.isfinite(fv) else None


def aggregate_runs(runs: Iterable[Mapping[str, Any]], *, thw_key: str = "thw",
                   attack_map: Mapping[str, str] | None = None
                   ) -> dict[tuple[str, str], dict[str, Stat]]:
    """Per (attack, strategy): a :class:`Stat` per metric (``ROW_SOURCES`` fields) over the
    runs' environments and seeds. With ``attack_map`` the attack is renamed (our name ->
    paper key) and runs of unmapped attacks are left out."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in runs:
        attack = str(r.get("attack"))
        if attack_map is not None:
            if attack not in attack_map:
                continue
            attack = attack_map[attack]
        groups.setdefault((attack, str(r.get("strategy"))), []).append(r)
    out: dict[tuple[str, str], dict[str, Stat]] = {}
    for key, rs in groups.items():
        stats: dict[str, Stat] = {}
        for source, _label, _unit in ROW_SOURCES.values():
            vals = tuple(v for v in (_metric_value(r, source, thw_key) for r in rs)
                         if v is not None)
            stats[source] = Stat(vals, len(rs))
        out[key] = stats
    return out


# ------------------------------------------------------------------------ Tables V-VII
def resiliency_table(
    runs: Sequence[Mapping[str, Any]],
    table: str,
    paper_json: str | Path,
    attack_map: Mapping[str, str] | None = None,
    *,
    spread: Spread = "minmax",
    thw_key: str = "thw",
    strategies: Mapping[str, str] = STRATEGY_COLUMNS,
) -> Table:
    """One of the paper's Tables V, VI, VII with our values next to the paper's.

    ``attack_map`` maps our attack names to the paper's attack keys; by default every run
    whose attack name is one of the table's keys maps to itself (the ``paper-*`` suites use the
    keys as names). ``strategies`` maps our strategy names to the paper's columns (a column
    the paper does not have is added after its own, with no paper values). Each of the
    paper's groups becomes one block: a header row with the attack headings, sub-header rows
    with the strategies and ``ours`` / ``paper``, then one row per metric; every row has
    ``1 + 6 * attacks`` cells. ``thw_key="thw_attack"`` scores the attack windows only
    (default: the whole drive, the paper's "percent of driving time").
    """
    tid = _table_id(table)
    tables = load_paper_tables(paper_json)
    if tid not in tables:
        raise ValueError(f"no table {table!r} in {paper_json}; available: "
                         + ", ".join(sorted(tables)))
    spec = tables[tid]
    keys = [a["key"] for a in spec["attacks"]]
    if attack_map is None:
        attack_map = {k: k for k in keys}
    unknown = sorted(set(attack_map.values()) - set(keys))
    if unknown:
        raise ValueError(f"attack_map names attacks that are not in Table {tid}: "
                         + ", ".join(repr(u) for u in unknown))
    agg = aggregate_runs(runs, thw_key=thw_key, attack_map=attack_map)
    paper_cells = spec["cells"]
    row_keys = [r["key"] for r in spec["rows"]]
    columns = list(spec["columns"])
    columns += [c for c in strategies.values() if c not in columns]
    col_to_strategy = {v: k for k, v in strategies.items()}

    records: list[dict[str, Any]] = []
    blocks: list[TableBlock] = []
    groups = spec.get("groups") or [None]
    for group in groups:
        attacks = [a for a in spec["attacks"] if group is None or a.get("group") == group]
        if not attacks:
            continue
        top = [""]
        sub1 = [""]
        sub2 = [""]
        for a in attacks:
            for i, col in enumerate(columns):
                top += [a["header"] if i == 0 else "", ""]
                sub1 += [col, ""]
                sub2 += ["ours", "paper"]
        body: list[list[str]] = []
        for rk in row_keys:
            source, label, unit = ROW_SOURCES[rk]
            row = [label]
            for a in attacks:
                for col in columns:
                    strategy = col_to_strategy.get(col, col)
                    stats = agg.get((a["key"], strategy))
                    paper_v = paper_cells.get(a["key"], {}).get(col, {}).get(rk)
                    stat = stats[source] if stats is not None else Stat((), 0)
                    if rk == "collision":
                        ours = (f"{int(sum(stat.values))}/{stat.n}" if stat.n else MISSING)
                    else:
                        ours = fmt_stat(stat, spread, PERCENT_DIGITS if unit == "%" else 2)
                    row += [ours, _fmt_paper(paper_v, rk)]
                    rec: dict[str, Any] = {
                        "table": tid, "group": a.get("group"), "paper_key": a["key"],
                        "header": a["header"], "strategy": strategy, "column": col,
                        "metric": rk, "label": label, "unit": unit,
                    }
                    rec.update(stat.as_dict())
                    if rk == "collision":
                        rec["collisions"] = int(sum(stat.values))
                    rec["ours"] = ours
                    rec["paper"] = paper_v
                    records.append(rec)
            body.append(row)
        blocks.append(TableBlock(group, [top, sub1, sub2], body))
    n_runs = {s.n_runs for stats in agg.values() for s in stats.values()}
    notes = [f"ours: mean over environments and seeds ({_runs_note(n_runs)} per cell)"
             + (", [min-max]" if spread == "minmax" else ", ±std" if spread == "std" else "")
             + "; Collision: runs with a collision / runs; paper: the paper's Table "
             + tid + "."]
    return Table(f"Table {tid}: {spec.get('caption', '')}".rstrip(": "), blocks, records,
                 notes)


def _runs_note(ns: set[int]) -> str:
    if not ns:
        return "no runs"
    lo, hi = min(ns), max(ns)
    return f"{lo} runs" if lo == hi else f"{lo}-{hi} runs"


# ------------------------------------------------------------------------ detection
DETECTION_HEADER = ["Attack", "Strategy", "Runs", "Unit", "Precision", "Recall", "F1",
                    "FP %", "Latency (s)"]


def detection_rows(runs: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Pooled detection scores per (attack, strategy) of runs with a ``detection`` object.

    Attacks keep the order of their first run; strategies go RACCON, Degrade ACC, Naive CACC,
    then any other (with the paper's design: as in :data:`PAPER_DESIGN_COLUMNS`). Each row
    has the pooled rates of :func:`pooled_detection` and its counts.
    """
    runs = list(runs)
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    order: list[str] = []
    for r in runs:
        det = r.get("detection")
        if not isinstance(det, Mapping):
            continue
        attack = str(r.get("attack"))
        if attack not in order:
            order.append(attack)
        groups.setdefault((attack, str(r.get("strategy"))), []).append(det)
    rank = {s: i for i, s in enumerate(strategy_columns(runs))}
    rows: list[dict[str, Any]] = []
    for attack, strategy in sorted(groups, key=lambda k: (order.index(k[0]),
                                                          rank.get(k[1], len(rank)), k[1])):
        pooled = pooled_detection(groups[(attack, strategy)])
        row = {"attack": attack, "strategy": strategy}
        row.update(pooled)
        rows.append(row)
    return rows


def detection_table(runs: Iterable[Mapping[str, Any]], title: str = "Detection") -> Table:
    """Precision, recall, F1, false positive % and latency per attack and strategy."""
    runs = list(runs)
    rows = detection_rows(runs)
    columns = strategy_columns(runs)  # labelled as in Tables V-VII of the same report
    body = []
    for r in rows:
        body.append([
            r["attack"], columns.get(r["strategy"], r["strategy"]), str(r["n_runs"]),
            r["unit"], fmt_num(r["precision"]), fmt_num(r["recall"]), fmt_num(r["f1"]),
            fmt_num(r["false_positive_pct"]), fmt_num(r["latency_s"]),
        ])
    notes = ["message unit: accepted messages, flagged if any step holding them was flagged; "
             "window unit (delivery prevention): attack windows with no-comm or an anomaly "
             "raised; counts pooled over runs before the rates."]
    return Table(title, [TableBlock(None, [list(DETECTION_HEADER)], body)], rows, notes)


# ------------------------------------------------------------------------ output
def _rows_table(rows: Sequence[Mapping[str, Any]], title: str) -> Table:
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    body = [[_plain(r.get(c)) for c in cols] for r in rows]
    return Table(title, [TableBlock(None, [cols], body)], [dict(r) for r in rows])


def _plain(v: Any) -> str:
    if v is None:
        return MISSING
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return fmt_num(v, 3)
    if isinstance(v, list | tuple | dict):
        return json.dumps(v)
    return str(v)


def records_csv(records: Sequence[Mapping[str, Any]]) -> str:
    """Records as CSV text: the union of their keys as columns, in order of appearance."""
    cols: list[str] = []
    for r in records:
        cols += [k for k in r if k not in cols]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if r.get(k) is None else
                        json.dumps(jsonable(r[k])) if isinstance(r.get(k), list | tuple | dict)
                        else r.get(k)) for k in cols})
    return buf.getvalue()


def write_table(table: Table | Sequence[Mapping[str, Any]], stem: str | Path,
                formats: Iterable[str] = ("md", "csv", "json")) -> dict[str, Path]:
    """Write ``stem.md`` (rendered), ``stem.csv`` (records) and ``stem.json`` (title, notes,
    records and the rendered blocks). ``table`` may be a :class:`Table` or a list of row dicts
    (rendered as a plain table). Returns the written paths by format."""
    if not isinstance(table, Table):
        table = _rows_table(list(table), Path(stem).name)
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    for fmt in formats:
        path = stem.with_name(stem.name + "." + fmt)
        if fmt == "md":
            path.write_text(render_markdown(table), encoding="utf-8")
        elif fmt == "csv":
            path.write_text(records_csv(table.records), encoding="utf-8")
        elif fmt == "json":
            doc = {
                "title": table.title,
                "notes": table.notes,
                "records": table.records,
                "blocks": [{"title": b.title, "header": b.header, "rows": b.rows}
                           for b in table.blocks],
            }
            path.write_text(json.dumps(jsonable(doc), indent=1), encoding="utf-8")
        else:
            raise ValueError(f"unknown table format {fmt!r} (md, csv, json)")
        written[fmt] = path
    return written
