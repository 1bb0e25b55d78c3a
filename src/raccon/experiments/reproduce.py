"""``raccon reproduce``: every experiment of the paper into one report.

:func:`reproduce` builds (or reuses) a data set and a model, runs the experiments named in
:data:`EXPERIMENTS` (or those asked for), and writes ``index.md`` and a self-contained
``index.html`` (figures as PNG files beside it) plus every table as CSV and JSON. The measured
times go in the footer; quick mode says so on the first page.
"""

from __future__ import annotations

import importlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from raccon.evaluation.tables import records_csv
from raccon.experiments.base import ExperimentContext, ExperimentResult
from raccon.reports.markdown import figure_markdown, markdown_to_html, relative_link
from raccon.world.config import WorldConfig
from raccon.world.environments import ENVIRONMENTS, Environment, parse_env_list
from raccon.world.executor import Shards, shards, worker_count

#: experiment name -> "module:function", in the paper's order
EXPERIMENTS: dict[str, str] = {
    "validation": "raccon.experiments.closed_loop:run_validation",
    "architectures": "raccon.experiments.models:run_architectures",
    "fnn-vs-tdnn": "raccon.experiments.table3:run_fnn_vs_tdnn",
    "global-vs-env": "raccon.experiments.models:run_global_vs_env",
    "impact": "raccon.experiments.closed_loop:run_impact",
    "thresholds": "raccon.experiments.thresholds:run_thresholds",
    "resiliency": "raccon.experiments.closed_loop:run_resiliency",
    "subversion": "raccon.experiments.subversion:run_subversion",
    "platoon": "raccon.experiments.platoon:run_platoon",  # beyond the paper
    "tradeoff": "raccon.experiments.tradeoff:run_tradeoff",  # beyond the paper
}
QUICK_ENVS = ("highway-day-windy,highway-night-rainy,suburban-day-clear,suburban-night-snowy,"
              "city-day-rainy,city-night-snowy")


def _experiment(name: str) -> Callable[[ExperimentContext], ExperimentResult]:
    mod, fn = EXPERIMENTS[name].split(":")
    func: Callable[[ExperimentContext], ExperimentResult] = getattr(
        importlib.import_module(mod), fn)
    return func


def _stage_progress(note: Callable[[str, float], None], name: str
                    ) -> Callable[[float], None]:
    return lambda frac: note(name, frac)


def parse_only(only: str | None) -> list[str]:
    """``--only``: None is every experiment; else comma-separated names, none of them empty
    (``--only ""`` or ``a,,b`` is refused, naming the position, not read as "all")."""
    if only is None:
        return list(EXPERIMENTS)
    choose = f"choose from {', '.join(EXPERIMENTS)}"
    items = [n.strip() for n in only.split(",")]
    for i, name in enumerate(items):
        if not name:
            where = f" (item {i + 1} of {len(items)})" if len(items) > 1 else ""
            raise ValueError(f"--only: got {only!r}{where}; an empty experiment name; {choose}")
    names = list(dict.fromkeys(items))
    bad = [n for n in names if n not in EXPERIMENTS]
    if bad:
        raise ValueError(f"unknown experiment(s) {', '.join(bad)}; choose from "
                         f"{', '.join(EXPERIMENTS)}")
    return names


def reproduce(out_dir: Path, *, quick: bool = False, only: Sequence[str] | None = None,
              data_dir: Path | None = None, model_dir: Path | None = None,
              real_dir: Path | None = None, envs: Sequence[Environment] | None = None,
              progress: Callable[[str, float], None] | None = None,
              workers: int | Shards = 1) -> Path:
    """Run the experiments and write the report; returns the path of ``index.md``.

    ``workers`` processes (one pool, opened before the data set) build the data set, train the
    bundle, fit Tables II and III's models and drive the closed-loop experiments' batches;
    the results do not depend on it."""
    from raccon.data.dataset import build_dataset, load_manifest
    from raccon.evaluation.evaluate import paper_tables_path
    from raccon.onboard.bundle import load_bundle
    from raccon.training.train import train_bundle

    worker_count(workers)  # a bad value said now, not after the data set and the training
    t_start = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(only) if only else list(EXPERIMENTS)
    timings: dict[str, float] = {}

    def note(stage: str, frac: float) -> None:
        if progress is not None:
            progress(stage, frac)

    with shards(workers) as pool:  # started on first use, shared by the training and the
        # experiments
        if data_dir is None:
            data_dir = out_dir / "dataset"
            t0 = time.perf_counter()
            build_dataset(data_dir, list(ENVIRONMENTS.values()), 3.0 if quick else 15.0, 0,
                          progress=lambda f: note("data set", f), workers=pool)
            timings["data set"] = time.perf_counter() - t0
        manifest = load_manifest(data_dir)
        if model_dir is None:
            model_dir = out_dir / "model"
            if (model_dir / "bundle.json").exists():
                load_bundle(model_dir)  # reuse a bundle this report folder already trained
            else:
                t0 = time.perf_counter()
                train_bundle(data_dir, model_dir, epochs=5 if quick else 30,
                             progress=lambda f: note("train", f), workers=pool)
                timings["train"] = time.perf_counter() - t0
        bundle = load_bundle(model_dir)
        env_list = list(envs) if envs else (parse_env_list(QUICK_ENVS) if quick
                                            else list(ENVIRONMENTS.values()))
        results: list[ExperimentResult] = []
        for name in names:
            ctx = ExperimentContext(
                out_dir=out_dir / name, data_dir=data_dir, model_dir=model_dir, envs=env_list,
                quick=quick, minutes=1.0 if quick else 5.0, epochs=3 if quick else 10,
                world=WorldConfig.model_validate(manifest["world"]), real_dir=real_dir,
                paper_tables=paper_tables_path(),
                progress=_stage_progress(note, name), workers=pool)
            ctx.out_dir.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            results.append(_experiment(name)(ctx))
            timings[name] = time.perf_counter() - t0
            note(name, 1.0)
    timings["total"] = time.perf_counter() - t_start
    return write_report(out_dir, results, timings, quick=quick, bundle_version=bundle.version,
                        data_hash=manifest["content_sha256"], envs=env_list)


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1e4 else f"{v:.0f}"
    if isinstance(v, dict | list):
        return json.dumps(v)[:60]
    return str(v)


def rows_markdown(rows: list[dict[str, Any]], max_rows: int = 60) -> str:
    if not rows:
        return "(no rows)"
    cols = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows[:max_rows]:
        lines.append("| " + " | ".join(_fmt(r.get(c)).replace("|", "/") for c in cols) + " |")
    if len(rows) > max_rows:
        lines.append(f"\n({len(rows) - max_rows} more rows in the CSV)")
    return "\n".join(lines)


def write_report(out_dir: Path, results: list[ExperimentResult], timings: dict[str, float], *,
                 quick: bool, bundle_version: str, data_hash: str,
                 envs: Sequence[Environment]) -> Path:
    parts = ["# RACCON: the paper's experiments, reproduced", ""]
    if quick:
        parts += ["> **Quick mode**: 6 environments, 1-minute drives, a 3-minute-per-environment "
                  "data set and few training epochs. Numbers are indicative only; run without "
                  "`--quick` for the full report.", ""]
    parts += [f"Model {bundle_version}, data set {data_hash[:12]}, environments: "
              f"{', '.join(e.name for e in envs)}.", "",
              "Every table also lies beside this page as CSV and JSON, in "
              f"[tables/]({relative_link(out_dir / 'tables', out_dir)}/). Where our "
              "numbers differ from the paper's, the table says why; nothing was tuned to "
              "match.", ""]
    (out_dir / "tables").mkdir(exist_ok=True)
    index: list[dict[str, Any]] = []
    for res in results:
        parts += [f"## {res.title}", ""]
        if res.skipped:
            parts += [f"*Skipped: {res.skipped}.*", ""]
            continue
        parts += [res.summary, ""]
        for label, target in res.links:
            link = relative_link(Path(target), out_dir)
            parts += [f"{label[:1].upper()}{label[1:]}: [{link}]({link})", ""]
        for t in res.tables:
            stem = out_dir / "tables" / f"{res.name}--{t.name}"
            stem.with_suffix(".csv").write_text(records_csv(t.rows))
            stem.with_suffix(".json").write_text(json.dumps(
                {"title": t.title, "why": t.why, "rows": t.rows}, indent=1, default=str))
            if t.markdown is not None:  # already titled, in the paper's layout
                parts += [t.markdown, ""]
            else:
                parts += [f"### {t.title}", "", rows_markdown(t.rows), ""]
            if t.why:
                parts += [f"*Why ours differ:* {t.why}.", ""]
            index.append({"experiment": res.name, "table": t.name, "rows": len(t.rows)})
        for fig in res.figures:
            caption = f"{res.title}: {fig.stem.replace('_', ' ').replace('--', ', ')}"
            parts += [figure_markdown(fig, out_dir, caption), ""]
    parts += ["---", "", "Measured times on this machine (s): "
              + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), ""]
    md = "\n".join(parts)
    path = out_dir / "index.md"
    path.write_text(md)
    (out_dir / "index.html").write_text(markdown_to_html(md, "RACCON: the paper's experiments"))
    (out_dir / "tables" / "index.json").write_text(json.dumps(index, indent=1))
    return path
