"""What every experiment of ``raccon reproduce`` takes and returns.

An experiment is a library function ``run_NAME(ctx: ExperimentContext) -> ExperimentResult``.
It writes its figures under ``ctx.out_dir`` and returns its tables as rows (lists of dicts),
each with the paper's numbers for the same cells where the paper has them, so the report can
put them side by side; it never tunes anything to match the paper.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from raccon.world.config import WorldConfig
from raccon.world.environments import Environment
from raccon.world.executor import Shards


@dataclass
class ExperimentContext:
    """Inputs shared by the experiments (built once by ``raccon reproduce``)."""

    out_dir: Path  # this experiment's own folder (figures go here)
    data_dir: Path  # a ``raccon data build`` output
    model_dir: Path  # a ``raccon train`` bundle trained on ``data_dir``
    envs: list[Environment]  # environments to evaluate in
    quick: bool  # shorter drives, fewer epochs, fewer environments
    seed: int = 1  # evaluation seed (the data set uses 0)
    minutes: float = 3.0  # drive length for closed-loop runs
    epochs: int = 30  # training epochs for models trained inside an experiment
    world: WorldConfig = field(default_factory=WorldConfig)
    real_dir: Path | None = None
    paper_tables: Path | None = None  # the package's copy of paper-tables.json
    progress: Callable[[float], None] | None = None
    #: the processes that fit the experiments' models and drive their closed-loop batches
    #: (raccon reproduce --workers): a count, or one pool every experiment shares
    workers: int | Shards = 1

    def report(self, frac: float) -> None:
        if self.progress is not None:
            self.progress(min(1.0, max(0.0, frac)))


@dataclass
class ResultTable:
    """A table: ``rows`` (dicts with the same keys), a title, and a note on the comparison.

    Where the paper has the same cells, put them in the rows themselves (columns named
    ``paper_...``) and a one-sentence ``why`` saying why ours differ.
    """

    name: str  # file stem, e.g. "table-II"
    title: str
    rows: list[dict[str, Any]]
    why: str = ""
    markdown: str | None = None  # a ready rendering (e.g. the paper's layout); else from rows


@dataclass
class ExperimentResult:
    name: str
    title: str
    summary: str  # a short paragraph for the report
    tables: list[ResultTable] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)  # PNGs under ctx.out_dir
    skipped: str | None = None  # why the experiment did not run (e.g. no --real)
    extra: dict[str, Any] = field(default_factory=dict)
    #: sub-reports the report links to, as (label, file): e.g. ("full report",
    #: ctx.out_dir / "validation.md"); written as Markdown links relative to index.md
    links: list[tuple[str, Path]] = field(default_factory=list)
