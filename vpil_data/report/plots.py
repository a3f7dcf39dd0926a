"""Every figure vpil draws, on figures it owns.

Each function makes its own :class:`matplotlib.figure.Figure` and saves it through the Agg
canvas: no pyplot state and no global backend switch, so drawing is safe inside any
caller (a notebook's own backend stays as it is). PNGs are written without a
``Software`` tag, so the same numbers give the same bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def figure(size: tuple[float, float]) -> Figure:
    """A figure of its own with an Agg canvas (what benchmarks draw on too)."""
    # imported here, not with the module: every stage imports this one, and matplotlib is
    # about a sixth of the CLI's start-up (python -X importtime), which most commands never draw
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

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
    """Several learners' deterministic evaluations against env steps, one seed each (the demo's
    figure; :func:`seeds_curves` with one run per method)."""
    seeds_curves(path, {method: [curve] for method, curve in curves.items()}, tiers, title)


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


def pair_count_scores(path: Path, result: dict, pairs) -> None:
    """The pair count's held-out scores: the decided pairs' Γ+ and Γ− sides (its two references)
    and the tied trajectories, whose mean places them between (``pairs``: the
    :class:`~vpil_data.mpe.pair_count.PairRecords` counted)."""
    score = dict(zip(result["episode_scores"]["episode_id"], result["episode_scores"]["score"]))
    decided = pairs.decided.astype(bool)
    groups = {"decided pairs, Γ+ side": pairs.plus_ids[decided], "decided pairs, Γ− side": pairs.minus_ids[decided],
              "tied pairs": np.concatenate([pairs.plus_ids[~decided], pairs.minus_ids[~decided]])}
    fig = figure((5.5, 3.4))
    ax = fig.subplots()
    bins = np.linspace(0, 1, 26)
    for label, ids in groups.items():
        values = [score[i] for i in ids.tolist() if i in score]  # none where the ties were not classified
        if values:
            ax.hist(values, bins=bins, alpha=0.5, label=f"{label} ({len(values)})")
    ax.set_xlabel("held-out P(expert | trajectory)"), ax.set_ylabel("trajectories")
    ax.set_title(f"pair count: α̂ = {result['alpha']:.3f} ({result['decided']} decided, "
                 f"{result['tied_expert_pairs']} of {result['tied']} ties expert)", fontsize=9)
    ax.legend(fontsize=8)
    _save(fig, path, 100)


def occupancy_recovery(path: Path, edges: Sequence[np.ndarray], maps: Sequence[np.ndarray], alpha: float,
                       tv_recovered: float, tv_gamma_plus: float) -> None:
    """Theorem 2 on a 2-D projection: p+, p−, the recovered p_E, the true expert and non-expert parts, with
    the total-variation distances to the true expert of the recovered p_E and of Γ+ alone."""
    titles = ["p+ (Γ+)", "p− (Γ−)", f"recovered p_E (α = {alpha:g})", "true expert", "true non-expert"]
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
                    f"{tv_recovered:.3f}, TV(p+, true expert) = {tv_gamma_plus:.3f}", fontsize=10)
    _save(fig, path, 90, tight=False)


def seeds_curves(path: Path, curves: dict[str, list[list[dict]]], tiers: dict[str, float], title: str) -> None:
    """Each method's deterministic evaluations against env steps: the mean over its seeds and,
    with several, the band from the lowest to the highest seed; the demonstrator tiers' returns
    (same action mode) as horizontal lines; a learner evaluated once (BC) is a dashed line."""
    fig = figure((6.4, 4))
    ax = fig.subplots()
    longest = max((row["step"] for runs in curves.values() for run in runs for row in run), default=1) or 1
    for method, runs in curves.items():
        length = min(len(run) for run in runs)
        values = np.array([[row["eval_return_mean"] for row in run[:length]] for run in runs])
        steps = [row["step"] for row in runs[0][:length]]
        label = method if len(runs) == 1 else f"{method} ({len(runs)} seeds)"
        if length > 1:
            line, = ax.plot(steps, values.mean(0), marker="o", markersize=3, label=label)
            if len(runs) > 1:
                ax.fill_between(steps, values.min(0), values.max(0), color=line.get_color(), alpha=0.2)
        else:
            ax.plot([0, longest], [values.mean()] * 2, linestyle="--", label=f"{label} (no env steps)")
    for tier, value in tiers.items():
        ax.axhline(value, color="grey", linewidth=0.8, linestyle=":" if tier != "expert" else "-")
        ax.annotate(tier, (longest, value), fontsize=7, color="grey", ha="right", va="bottom")
    ax.set_xlabel("env steps"), ax.set_ylabel("return (mean action)"), ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    _save(fig, path, 100)


def alpha_estimates(path: Path, estimates: dict[str, dict[str, list[tuple[float, float]]]], title: str) -> None:
    """Figure 3: (a, b, ...) α̂ against α per estimator, under and over (``count``: the pair count),
    with y = x: the mean over the (α, α̂) points of each α and, where an α has several (annotation
    seeds), a band from their 10th to their 90th percentile; then the thrown-data ratio
    differences of the mean α̂ against the true α on Γ+, (1 − α̂)² − (1 − α)², and on Γ−,
    α̂² − α², per estimator and direction."""

    def by_alpha(points: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        alphas = np.array(sorted({a for a, h in points if h is not None}))
        hats = [np.array([h for a, h in points if a == alpha and h is not None]) for alpha in alphas]
        return (alphas, np.array([h.mean() for h in hats]), np.array([np.percentile(h, 10) for h in hats]),
                np.array([np.percentile(h, 90) for h in hats]))

    panels = list(estimates) + ["Γ+", "Γ−"]
    fig = figure((3.2 * len(panels), 3.2))
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    styles = {"under": "o-", "over": "s--", "count": "D-"}
    for ax, estimator in zip(axes, estimates):
        for direction, points in estimates[estimator].items():
            alphas, mean, low, high = by_alpha(points)
            line, = ax.plot(alphas, mean, styles.get(direction, "o-"), label=direction)
            if any(sum(a == alpha for a, _ in points) > 1 for alpha in alphas):
                ax.fill_between(alphas, low, high, color=line.get_color(), alpha=0.2)
        top = max([0.6] + [a + 0.05 for points in estimates[estimator].values() for a, _ in points])
        ax.plot([0, 1], [0, 1], color="grey", linewidth=0.8, label="y = x")
        ax.set_xlim(0, min(1.0, top)), ax.set_ylim(0, 1), ax.set_xlabel("α"), ax.set_ylabel("α̂")
        ax.set_title(f"{estimator}", fontsize=9), ax.legend(fontsize=7)
    for ax, side in zip(axes[len(estimates):], ("Γ+", "Γ−")):
        for estimator in estimates:
            for direction, points in estimates[estimator].items():
                alphas, hats, _, _ = by_alpha(points)
                diff = (1 - hats) ** 2 - (1 - alphas) ** 2 if side == "Γ+" else hats ** 2 - alphas ** 2
                ax.plot(alphas, diff, styles.get(direction, "o-"), label=f"{estimator} {direction}")
        ax.axhline(0, color="grey", linewidth=0.8)
        ax.set_xlabel("α"), ax.set_ylabel("thrown-data ratio difference"), ax.set_title(f"on {side}", fontsize=9)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    _save(fig, path, 100)


def noise_robustness(path: Path, fractions: dict[str, list[tuple[float, float]]], title: str) -> None:
    """Figure 4: COMPILER's final (normalised) return given α + ε as a fraction of its return given α, against ε."""
    fig = figure((5, 3.4))
    ax = fig.subplots()
    for label, points in fractions.items():
        points = sorted(points)
        ax.plot([e for e, _ in points], [f for _, f in points], "o-", label=label)
    ax.axhline(1.0, color="grey", linewidth=0.8)
    ax.set_xlabel("ε"), ax.set_ylabel("return at α + ε / return at α"), ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    _save(fig, path, 100)
