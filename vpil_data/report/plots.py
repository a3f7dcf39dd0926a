"""Every figure vpil draws, on figures it owns.

Each function makes its own :class:`matplotlib.figure.Figure` and saves it through the Agg
canvas: no pyplot state and no global backend switch, so drawing is safe inside any
caller (a notebook's own backend stays as it is). PNGs are written without a
``Software`` tag, so the same numbers give the same bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def figure(size: tuple[float, float]) -> Figure:
    """A figure of its own with an Agg canvas (what benchmarks draw on too)."""
    made = Figure(figsize=size)
    FigureCanvasAgg(made)
    return made


def _save(fig: Figure, path: Path, dpi: int, tight: bool = True) -> None:
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi, metadata={"Software": None})


def learning_curve(path: Path, curve: list[dict], title: str) -> None:
    """A policy's deterministic evaluation and last-100 training return against env steps."""
    fig = figure((5, 3.2))
    ax = fig.subplots()
    steps = [row["step"] for row in curve]
    ax.plot(steps, [row["eval_return_mean"] for row in curve], marker="o", label="deterministic evaluation")
    ax.plot(steps, [row["train_return_last100"] for row in curve], label="last 100 training episodes")
    ax.set_xlabel("env steps"), ax.set_ylabel("return"), ax.set_title(title)
    ax.legend(fontsize=8)
    _save(fig, path, 100)


def methods_curves(path: Path, curves: dict[str, list[dict]], tiers: dict[str, float], title: str) -> None:
    """Several learners' deterministic evaluations against env steps, with the demonstrator
    tiers' returns (same action mode) as horizontal lines; a learner evaluated once (BC) is a
    dashed line at its return."""
    fig = figure((6.4, 4))
    ax = fig.subplots()
    longest = max((row["step"] for curve in curves.values() for row in curve), default=1) or 1
    for method, curve in curves.items():
        steps = [row["step"] for row in curve]
        returns = [row["eval_return_mean"] for row in curve]
        if len(curve) > 1:
            ax.plot(steps, returns, marker="o", markersize=3, label=method)
        else:
            ax.plot([0, longest], returns * 2, linestyle="--", label=f"{method} (no env steps)")
    for tier, value in tiers.items():
        ax.axhline(value, color="grey", linewidth=0.8, linestyle=":" if tier != "expert" else "-")
        ax.annotate(tier, (longest, value), fontsize=7, color="grey", ha="right", va="bottom")
    ax.set_xlabel("env steps"), ax.set_ylabel("return (mean action)"), ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    _save(fig, path, 100)


def alpha_trace(path: Path, results: list[dict], estimator: str) -> None:
    """α̂ per iteration of Algorithm 1, one line per direction."""
    fig = figure((5, 3.2))
    ax = fig.subplots()
    for r in results:
        steps = [t["iteration"] for t in r["trace"]]
        ax.plot(steps, [t["alpha"] for t in r["trace"]], marker="o", label=f"α̂ ({r['direction']})")
    ax.set_xlabel("iteration"), ax.set_ylabel("α̂"), ax.set_title(f"expert ratio estimate ({estimator})")
    ax.set_ylim(0, 1)
    ax.legend()
    _save(fig, path, 100)


def occupancy_recovery(path: Path, edges: Sequence[np.ndarray], maps: Sequence[np.ndarray], metrics: dict) -> None:
    """Theorem 2 on a 2-D projection: p+, p−, the recovered p_E, the true expert and non-expert parts."""
    titles = ["p+ (Γ+)", "p− (Γ−)", f"recovered p_E (α = {metrics['alpha']:g})", "true expert", "true non-expert"]
    fig = figure((17, 3.6))
    axes = fig.subplots(1, 5)
    top = max(float(np.abs(m).max()) for m in maps) or 1.0
    for ax, title, data in zip(axes, titles, maps):
        image = ax.imshow(data.T, origin="lower", aspect="auto", cmap="RdBu_r", vmin=-top, vmax=top,
                          extent=(edges[0][0], edges[0][-1], edges[1][0], edges[1][-1]))
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("PC 1")
    axes[0].set_ylabel("PC 2")
    fig.colorbar(image, ax=axes, shrink=0.85)
    fig.suptitle(f"Theorem 2 on a PCA projection of (s, a): TV(recovered, true expert) = "
                    f"{metrics['tv_recovered_vs_true_expert']:.3f}, TV(p+, true expert) = "
                    f"{metrics['tv_gamma_plus_vs_true_expert']:.3f}", fontsize=10)
    _save(fig, path, 90, tight=False)
