"""Stage: estimate the expert ratio α from Γ+ and Γ− alone (Algorithm 1, COMPILER-E).

Each iteration trains a classifier of D+ against D− on (s, a), scores held-out
transitions, and estimates by mixture-proportion estimation (paper, eq. 4-7):

- ``under`` (the paper's choice): Γ− is the component inside the mixture Γ+, with weight
  β1 = (1 − α)/(1 + α), so α̂ = (1 − β̂)/(1 + β̂);
- ``over``: Γ+ is the component inside Γ−, β2 = α/(2 − α), so α̂ = 2β̂/(1 + β̂).

Then data selection (Algorithm 1, lines 7-8): D+ becomes the (2α̂ − α̂²) fraction of Γ+
with the highest scores, D− the (1 − α̂²) fraction of Γ− with the lowest, and the next
iteration trains on them. Held-out episodes (a split by episode, so no trajectory is on
both sides of it) give the scores the estimator sees.

Only :func:`vpil_data.stages.annotate.load_gamma` feeds this stage: it never reads the
ground truth.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field

import numpy as np

from vpil_data.artifacts.store import Draft, Store
from vpil_data.errors import InputError
from vpil_data.formats.tables import write_table
from vpil_data.mpe import ESTIMATORS
from vpil_data.mpe.classifier import ClassifierConfig, train_classifier
from vpil_data.stages import annotate
from vpil_data.stages.base import Progress, StageResult, config_dict, find_or_create, no_progress

KIND = "alpha-estimate"
DIRECTIONS = ("under", "over")


@dataclass(frozen=True)
class EstimateAlphaConfig:
    """Settings of ``vpil estimate-alpha``.

    Attributes:
        annotation: ref of the annotation artifact.
        estimator: mixture-proportion estimator: ``bbe``, ``km1``, ``km2`` or ``en``.
        directions: ``("under",)``, ``("over",)`` or both; the first is the reported α̂.
        iterations: I, rounds of classifier training and data selection.
        holdout: fraction of each side's episodes held out for scoring.
        classifier: the Γ+ vs Γ− classifier.
        seed: seeds the split, the subsets and the classifier.
        name: the artifact's name (default: the annotation's name).
    """

    annotation: str
    estimator: str = "bbe"
    directions: tuple[str, ...] = ("under",)
    iterations: int = 3
    holdout: float = 0.3
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    seed: int = 0
    name: str | None = None

    def validate(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise InputError(f"unknown estimator {self.estimator!r}: choose from {', '.join(ESTIMATORS)}")
        if not self.directions or any(d not in DIRECTIONS for d in self.directions) or len(set(self.directions)) != len(self.directions):
            raise InputError(f"--direction must be under, over or both, got {','.join(self.directions)}")
        if self.iterations < 1:
            raise InputError(f"--iterations must be positive, got {self.iterations}")
        if not 0 < self.holdout < 1:
            raise InputError(f"holdout must be inside (0, 1), got {self.holdout}")
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        self.classifier.validate()


def alpha_from_beta(beta: float, direction: str) -> float:
    """Eq. 7: α̂ = (1 − β)/(1 + β) (under) or 2β/(1 + β) (over)."""
    return (1 - beta) / (1 + beta) if direction == "under" else 2 * beta / (1 + beta)


def split_episodes(ids: np.ndarray, holdout: float, rng: np.random.Generator) -> np.ndarray:
    """Boolean mask over transitions: True where the transition's episode is held out."""
    episodes = np.unique(ids)
    if len(episodes) < 2:
        raise InputError(f"Γ± needs at least 2 episodes per side to hold some out, got {len(episodes)}")
    n_held = min(len(episodes) - 1, max(1, int(round(holdout * len(episodes)))))
    held = rng.choice(episodes, n_held, replace=False)
    return np.isin(ids, held)


def estimate(gamma: annotate.Gamma, config: EstimateAlphaConfig, direction: str,
             progress: Progress = no_progress) -> dict:
    """Run Algorithm 1 in one direction; return α̂, β̂ and the trace per iteration."""
    rng = np.random.default_rng([config.seed, DIRECTIONS.index(direction)])
    features = lambda t: np.concatenate([t.observations, t.actions.astype(np.float64)], axis=1)  # noqa: E731
    plus_x, minus_x = features(gamma.plus), features(gamma.minus)
    for name, x in (("Γ+", plus_x), ("Γ−", minus_x)):
        if not np.isfinite(x).all():
            raise InputError(f"{name} holds non-finite observations or actions")
    plus_held = split_episodes(gamma.plus.episode_ids, config.holdout, rng)
    minus_held = split_episodes(gamma.minus.episode_ids, config.holdout, rng)
    selected_plus, selected_minus = ~plus_held, ~minus_held  # D+ and D− (training parts)
    trace = []
    for iteration in range(config.iterations):
        model, report = train_classifier(plus_x[selected_plus], minus_x[selected_minus], config.classifier, rng)
        plus_scores, minus_scores = model.score(plus_x), model.score(minus_x)
        held_plus, held_minus = plus_scores[plus_held], minus_scores[minus_held]
        if not (np.isfinite(held_plus).all() and np.isfinite(held_minus).all()):
            raise InputError("the classifier produced non-finite scores")
        if direction == "under":  # component Γ−: "looks like Γ−" is 1 − f
            result = ESTIMATORS[config.estimator](1 - held_minus, 1 - held_plus)
        else:  # component Γ+
            result = ESTIMATORS[config.estimator](held_plus, held_minus)
        raw_alpha = alpha_from_beta(result.beta, direction)
        alpha = float(np.clip(raw_alpha, 1e-6, 1.0))
        # Algorithm 1, lines 7-8: keep the top (2α̂ − α̂²) of Γ+ and the bottom (1 − α̂²) of Γ−,
        # among the training episodes (held-out ones only ever score).
        keep_plus = _top_fraction(plus_scores, ~plus_held, 2 * alpha - alpha**2, highest=True)
        keep_minus = _top_fraction(minus_scores, ~minus_held, 1 - alpha**2, highest=False)
        trace.append({
            "iteration": iteration + 1, "beta": result.beta, "raw_beta": result.raw_beta, "alpha": alpha,
            "clipped": bool(result.clipped or raw_alpha != alpha),
            "train_plus": int(selected_plus.sum()), "train_minus": int(selected_minus.sum()),
            "held_plus": int(plus_held.sum()), "held_minus": int(minus_held.sum()),
            "classifier_epochs": report.epochs, "validation_loss": report.validation_loss,
            "validation_accuracy": report.validation_accuracy,
            "held_out_auc": _auc(held_plus, held_minus), "estimator_details": result.details,
        })
        selected_plus, selected_minus = keep_plus, keep_minus
        progress(f"α̂ {direction}", iteration + 1, config.iterations, alpha=alpha)
    last = trace[-1]
    return {"direction": direction, "alpha": last["alpha"], "beta": last["beta"], "clipped": last["clipped"],
            "trace": trace}


def _top_fraction(scores: np.ndarray, eligible: np.ndarray, fraction: float, highest: bool) -> np.ndarray:
    """Mask of the ``fraction`` of eligible rows with the highest (or lowest) scores."""
    index = np.flatnonzero(eligible)
    keep = max(1, int(round(np.clip(fraction, 0, 1) * len(index))))
    order = np.argsort(-scores[index] if highest else scores[index], kind="stable")
    mask = np.zeros(len(scores), dtype=bool)
    mask[index[order[:keep]]] = True
    return mask


def _auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Area under the ROC curve of positive vs negative scores (Mann-Whitney U)."""
    ranks = np.argsort(np.argsort(np.concatenate([positive, negative]), kind="stable"), kind="stable") + 1
    return float((ranks[: len(positive)].sum() - len(positive) * (len(positive) + 1) / 2) / (len(positive) * len(negative)))


def run(config: EstimateAlphaConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Estimate α; write an ``alpha-estimate`` artifact with the per-iteration trace and a plot."""
    config.validate()
    annotation = store.resolve(config.annotation, annotate.KIND)
    plain = config_dict(config) | {"annotation": annotation.ref, "name": config.name or annotation.name}

    def write(draft: Draft) -> None:
        start = time.perf_counter()
        gamma = annotate.load_gamma(annotation, store)
        results = [estimate(gamma, config, direction, progress) for direction in config.directions]
        seconds = time.perf_counter() - start  # in the manifest only: data files stay byte-reproducible
        (draft.path / "estimate.json").write_text(json.dumps(results, indent=1, sort_keys=True, default=float) + "\n")
        write_table(draft.path / "trace.parquet", "alpha-trace", {
            column: [step[key] for r in results for step in r["trace"]] if key else
            [r["direction"] for r in results for _ in r["trace"]]
            for column, key in (("direction", None), ("iteration", "iteration"), ("alpha", "alpha"), ("beta", "beta"),
                                ("train_plus", "train_plus"), ("train_minus", "train_minus"),
                                ("validation_accuracy", "validation_accuracy"), ("held_out_auc", "held_out_auc"))
        })
        _plot(results, draft.path / "alpha.png", config.estimator)
        draft.metrics.update({
            "alpha": results[0]["alpha"], "beta": results[0]["beta"], "direction": results[0]["direction"],
            "clipped": results[0]["clipped"],
            **{f"alpha_{r['direction']}": r["alpha"] for r in results},
            "flags": [f"{r['direction']}: estimate outside (0, 1] was clipped" for r in results if r["clipped"]],
            "gamma_plus_transitions": len(gamma.plus.steps), "gamma_minus_transitions": len(gamma.minus.steps),
            "wall_time_s": round(seconds, 2),
        })

    return find_or_create(store, KIND, config.name or annotation.name, plain, [annotation], write, force)


def _plot(results: list[dict], path, estimator: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    for r in results:
        steps = [t["iteration"] for t in r["trace"]]
        ax.plot(steps, [t["alpha"] for t in r["trace"]], marker="o", label=f"α̂ ({r['direction']})")
    ax.set_xlabel("iteration"), ax.set_ylabel("α̂"), ax.set_title(f"expert ratio estimate ({estimator})")
    ax.set_ylim(0, 1)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)
