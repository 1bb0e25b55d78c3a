"""Figures for single runs (matplotlib, no pyplot state: safe in batch jobs)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from raccon.world import layout as lay


def _shade(ax: Any, t: np.ndarray, active: np.ndarray) -> None:
    """Shade the spans where ``active`` is set."""
    if not active.any():
        return
    on = np.flatnonzero(np.diff(np.r_[0, active.astype(np.int8), 0]))
    for s, e in zip(on[::2], on[1::2], strict=True):
        ax.axvspan(t[s], t[min(e, len(t)) - 1], color="tab:red", alpha=0.15, lw=0)


def plot_run(trace: np.ndarray, run: dict[str, Any], path: Path,
             flags: np.ndarray | None = None) -> None:
    """THW, gap and accelerations over time with attack windows shaded; with ``flags`` (one
    per trace sample: did the defence flag the step?) a fourth panel shows the detection."""
    t = trace[:, lay.T_T]
    active = trace[:, lay.T_ATTACK] > 0.5
    fig = Figure(figsize=(9, 8.5 if flags is not None else 7), dpi=90)
    axes = fig.subplots(4 if flags is not None else 3, 1, sharex=True,
                        height_ratios=[3, 3, 3, 1] if flags is not None else None)
    ax = axes[0]
    ax.plot(t, trace[:, lay.T_THW], lw=0.8, color="tab:blue", label="THW")
    ax.axhline(0.55, color="k", ls="--", lw=0.7, label="0.55 s")
    ax.axhline(0.75, color="gray", ls=":", lw=0.7, label="0.75 s")
    ax.set_ylabel("THW (s)")
    thw = trace[:, lay.T_THW]
    finite = thw[np.isfinite(thw)]
    if finite.size:
        ax.set_ylim(0, min(3.0, max(1.0, float(np.nanpercentile(finite, 99.5)) * 1.1)))
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    ax = axes[1]
    ax.plot(t, trace[:, lay.T_GAP_TRUE], lw=0.8, label="gap (true)")
    ax.plot(t, trace[:, lay.T_VE], lw=0.8, label="ego speed (m/s)")
    ax.set_ylabel("gap (m), speed (m/s)")
    ax.legend(loc="upper right", fontsize=7)
    ax = axes[2]
    ax.plot(t, trace[:, lay.T_AP_TRUE], lw=0.8, label="a_P true")
    ax.plot(t, trace[:, lay.T_V2V_A], lw=0.8, alpha=0.8, label="a_P held (V2V)")
    ax.plot(t, trace[:, lay.T_AE], lw=0.8, label="a_E actual")
    ax.set_ylabel("acceleration (m/s²)")
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    if flags is not None:
        ax = axes[3]
        ax.step(t, flags[: len(t)].astype(float), where="post", lw=0.8, color="tab:purple")
        ax.set_yticks([0, 1], ["ok", "flag"])
        ax.set_ylabel("defence")
    axes[-1].set_xlabel("time (s)")
    for a in axes:
        _shade(a, t, active)
        a.grid(alpha=0.3)
    title = f"{run['env']} · {run['attack']} · {run['strategy']} · seed {run['seed']}"
    if run.get("collision"):
        title += f" · COLLISION at {run['collision_time_s']:.1f} s"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)


def plot_strategies(traces: dict[str, np.ndarray], title: str, path: Path) -> None:
    """THW and ego acceleration of one scenario under several strategies."""
    fig = Figure(figsize=(9, 6), dpi=90)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    active = None
    for name, tr in traces.items():
        t = tr[:, lay.T_T]
        ax1.plot(t, tr[:, lay.T_THW], lw=0.9, label=name)
        ax2.plot(t, tr[:, lay.T_AE], lw=0.8, label=name)
        active = (t, tr[:, lay.T_ATTACK] > 0.5)
    ax1.axhline(0.55, color="k", ls="--", lw=0.7)
    ax1.axhline(0.75, color="gray", ls=":", lw=0.7)
    ax1.set_ylabel("THW (s)")
    ax1.set_ylim(0, 2.0)
    ax2.set_ylabel("ego acceleration (m/s²)")
    ax2.set_xlabel("time (s)")
    for ax in (ax1, ax2):
        if active is not None:
            _shade(ax, active[0], active[1])
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
