"""Stage: estimate the expert ratio α from Γ+ and Γ− alone (Algorithm 1, COMPILER-E).

Each iteration trains a classifier of D+ against D− on (s, a), scores held-out
transitions, and estimates by mixture-proportion estimation (paper, eq. 4-7):

- ``under`` (the paper's choice): Γ− is the component inside the mixture Γ+, with weight
  β1 = (1 − α)/(1 + α), so α̂ = (1 − β̂)/(1 + β̂);
- ``over``: Γ+ is the component inside Γ−, β2 = α/(2 − α), so α̂ = 2β̂/(1 + β̂).

Then data selection, one of two schedules:

- ``paper`` (Algorithm 1, lines 7-8): D+ becomes the (2α̂ − α̂²) fraction of Γ+ with the
  highest scores, D− the (1 − α̂²) fraction of Γ− with the lowest;
- ``reference`` (the COMPILER code): with thrown_i = linspace(0.1, 0.5, I)[i], the
  (1 − α̂)²·thrown_i lowest-scored of Γ+ and the α̂²·thrown_i highest-scored of Γ− swap
  sides, always starting from the full training parts.

The scores the estimator sees are held out: episodes are split into folds, and each fold
is scored by a classifier trained on the other folds (cross-fitting), so no trajectory
is scored by a classifier that saw it and every trajectory is scored.

α is a ratio of *trajectories*, but a classifier sees transitions, and expert episodes
are usually longer (a non-expert hopper falls): counted per transition, Γ+ holds far
more than 2α − α² expert data. So every episode contributes the same number of
transitions (``per_episode``, drawn uniformly from its steps), which makes the
transition-level mixture proportions the trajectory-level ones the estimator inverts.

``score_level="episode"`` (the default) goes one step further: the estimator sees one
score per trajectory, the mean of its transitions' held-out scores, and the selection
keeps or drops whole trajectories. The mixture structure is the same (Γ+ and Γ− are
mixtures of expert and non-expert *trajectories*), but the irreducibility MPE needs (a
region that only the component reaches) holds far better for whole trajectories than for
single (s, a): a hopper's first steps look alike whoever controls it. The default runs one
iteration, because whole-trajectory selection moved later estimates away from α on
Hopper; ``score_level="transition", iterations=3`` is Algorithm 1 as the paper prints it
(docs/benchmarks.md measures both).

Only :func:`vpil_data.stages.annotate.load_gamma` feeds this stage: it never reads the
ground truth.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from functools import cached_property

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
SELECTIONS = ("paper", "reference")
SCORE_LEVELS = ("transition", "episode")


@dataclass(frozen=True)
class EstimateAlphaConfig:
    """Settings of ``vpil estimate-alpha``.

    Attributes:
        annotation: ref of the annotation artifact.
        estimator: mixture-proportion estimator: ``bbe``, ``km1``, ``km2`` or ``en``.
        directions: ``("under",)``, ``("over",)`` or both; the first is the reported α̂.
        iterations: I, rounds of classifier training and data selection.
        folds: cross-fitting folds: episodes are split into this many folds and each fold
            is scored by a classifier trained on the others, so every episode gets a
            held-out score (one fixed held-out split would leave the estimate at the
            mercy of how many experts happen to land in it).
        selection: data-selection schedule, ``paper`` or ``reference`` (module docstring).
        per_episode: transitions drawn from each episode, so each trajectory weighs the
            same; 0 uses every transition as it is (per-transition proportions).
        score_level: ``transition`` (Algorithm 1: the estimator sees every (s, a) score) or
            ``episode`` (one score per trajectory, the mean of its transitions'; module
            docstring).
        classifier: the Γ+ vs Γ− classifier.
        seed: seeds the split, the subsets and the classifier.
        name: the artifact's name (default: the annotation's name).
    """

    annotation: str
    estimator: str = "bbe"
    directions: tuple[str, ...] = ("under",)
    iterations: int = 1
    folds: int = 2
    selection: str = "paper"
    per_episode: int = 200
    score_level: str = "episode"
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
        if self.selection not in SELECTIONS:
            raise InputError(f"unknown selection {self.selection!r}: choose from {', '.join(SELECTIONS)}")
        if self.score_level not in SCORE_LEVELS:
            raise InputError(f"unknown score level {self.score_level!r}: choose from {', '.join(SCORE_LEVELS)}")
        if self.per_episode < 0:
            raise InputError(f"--per-episode must be non-negative, got {self.per_episode}")
        if self.folds < 2:
            raise InputError(f"--folds must be at least 2, got {self.folds}")
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        self.classifier.validate()


def alpha_from_beta(beta: float, direction: str) -> float:
    """Eq. 7: α̂ = (1 − β)/(1 + β) (under) or 2β/(1 + β) (over)."""
    return (1 - beta) / (1 + beta) if direction == "under" else 2 * beta / (1 + beta)


def episode_folds(ids: np.ndarray, folds: int, rng: np.random.Generator) -> np.ndarray:
    """Fold index of every transition; an episode's transitions share one fold."""
    episodes = np.unique(ids)
    if len(episodes) < folds:
        raise InputError(f"Γ± needs at least {folds} episodes per side to cross-fit, got {len(episodes)}")
    fold_of = dict(zip(rng.permutation(episodes).tolist(), np.arange(len(episodes)) % folds))
    return np.array([fold_of[i] for i in ids.tolist()], dtype=np.int64)


def balanced_rows(episode_ids: np.ndarray, per_episode: int, rng: np.random.Generator) -> np.ndarray:
    """Row indices drawing ``per_episode`` transitions from every episode (all rows if 0).

    Without replacement where an episode is long enough, with replacement where it is
    shorter, so every episode carries the same weight.
    """
    if per_episode == 0:
        return np.arange(len(episode_ids))
    rows = []
    for episode in np.unique(episode_ids):
        own = np.flatnonzero(episode_ids == episode)
        rows.append(np.sort(rng.choice(own, per_episode, replace=len(own) < per_episode)))
    return np.concatenate(rows)


@dataclass(frozen=True)
class _Side:
    """One of Γ+ and Γ− as the estimator uses it: the drawn rows, their episodes and folds."""

    x: np.ndarray  # concat(s, a) of the drawn rows
    episodes: np.ndarray  # episode id of every row
    fold: np.ndarray  # cross-fitting fold of every row
    by_episode: bool  # score_level "episode": the estimator sees, and selection counts, whole episodes

    @property
    def units(self) -> np.ndarray | None:
        """Per row, the unit of selection: its episode, or None (the row itself)."""
        return self.episodes if self.by_episode else None

    @cached_property
    def seen(self) -> np.ndarray | slice:
        """The rows whose scores the estimator sees: one per episode, or all."""
        return _first_rows(self.episodes) if self.by_episode else slice(None)


def estimate(gamma: annotate.Gamma, config: EstimateAlphaConfig, progress: Progress = no_progress) -> list[dict]:
    """Run Algorithm 1 in each of ``config.directions``; per direction α̂, β̂ and the trace.

    Iteration 1 fits Γ+ against Γ− whatever the direction, so its classifiers and scores are
    shared: there the directions are two readings of the same scores (eq. 7); from
    iteration 2 on they differ, since each selects data by its own α̂.
    """
    # One random stream for every direction (the one `under` has always drawn from), so a
    # direction's estimate does not depend on which others were asked for.
    rng = np.random.default_rng([config.seed, 0])
    drawn = [_draw_rows(transitions, name, config.per_episode, rng)
             for transitions, name in ((gamma.plus, "Γ+"), (gamma.minus, "Γ−"))]
    # Folds only after both sides' rows: the order of draws that keeps earlier artifacts reproducible.
    plus, minus = (_Side(x, episodes, episode_folds(episodes, config.folds, rng), config.score_level == "episode")
                   for x, episodes in drawn)
    first = _cross_fit(plus, minus, _full_sets(plus, minus), config, rng)
    return [_run_direction(plus, minus, config, direction, first, copy.deepcopy(rng), progress)
            for direction in config.directions]


def _draw_rows(transitions: annotate.Transitions, name: str, per_episode: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """concat(s, a) and episode ids of ``per_episode`` rows drawn from every episode."""
    x = np.concatenate([transitions.observations, transitions.actions.astype(np.float64)], axis=1)
    if not np.isfinite(x).all():
        raise InputError(f"{name} holds non-finite observations or actions")
    rows = balanced_rows(transitions.episode_ids, per_episode, rng)
    return x[rows], transitions.episode_ids[rows]


def _full_sets(plus: _Side, minus: _Side) -> tuple[np.ndarray, ...]:
    """D+ = Γ+ and D− = Γ−, as the masks of :func:`_cross_fit`."""
    return (np.ones(len(plus.x), bool), np.ones(len(minus.x), bool),
            np.zeros(len(minus.x), bool), np.zeros(len(plus.x), bool))


def _cross_fit(plus: _Side, minus: _Side, masks: tuple[np.ndarray, ...], config: EstimateAlphaConfig,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list]:
    """Held-out scores of every row: each fold scored by a classifier fitted on the others.

    ``masks``: which rows of Γ+ are in D+, of Γ− in D−, of Γ− in D+ and of Γ+ in D− (the
    reference schedule swaps some rows between the sides).
    """
    plus_in_dplus, minus_in_dminus, minus_in_dplus, plus_in_dminus = masks
    plus_scores, minus_scores, reports = np.empty(len(plus.x)), np.empty(len(minus.x)), []
    for fold in range(config.folds):
        outside_plus, outside_minus = plus.fold != fold, minus.fold != fold
        model, report = train_classifier(
            np.concatenate([plus.x[plus_in_dplus & outside_plus], minus.x[minus_in_dplus & outside_minus]]),
            np.concatenate([minus.x[minus_in_dminus & outside_minus], plus.x[plus_in_dminus & outside_plus]]),
            config.classifier, rng)
        plus_scores[~outside_plus], minus_scores[~outside_minus] = (
            model.score(plus.x[~outside_plus]), model.score(minus.x[~outside_minus]))
        reports.append(report)
    if not (np.isfinite(plus_scores).all() and np.isfinite(minus_scores).all()):
        raise InputError("the classifier produced non-finite scores")
    if plus.by_episode:  # every row carries its trajectory's mean score
        plus_scores, minus_scores = episode_means(plus_scores, plus.episodes), episode_means(minus_scores, minus.episodes)
    return plus_scores, minus_scores, reports


def _run_direction(plus: _Side, minus: _Side, config: EstimateAlphaConfig, direction: str, first: tuple,
                   rng: np.random.Generator, progress: Progress) -> dict:
    """Algorithm 1 in one direction, from the shared first iteration's scores."""
    plus_in_dplus, minus_in_dminus, minus_in_dplus, plus_in_dminus = _full_sets(plus, minus)
    thrown = np.linspace(0.1, 0.5, config.iterations)
    trace = []
    for iteration in range(config.iterations):
        masks = (plus_in_dplus, minus_in_dminus, minus_in_dplus, plus_in_dminus)
        plus_scores, minus_scores, reports = first if iteration == 0 else _cross_fit(plus, minus, masks, config, rng)
        if direction == "under":  # component Γ−: "looks like Γ−" is 1 − f
            result = ESTIMATORS[config.estimator](1 - minus_scores[minus.seen], 1 - plus_scores[plus.seen])
        else:  # component Γ+
            result = ESTIMATORS[config.estimator](plus_scores[plus.seen], minus_scores[minus.seen])
        raw_alpha = alpha_from_beta(result.beta, direction)
        alpha = float(np.clip(raw_alpha, 1e-6, 1.0))
        sizes = (int(plus_in_dplus.sum() + minus_in_dplus.sum()), int(minus_in_dminus.sum() + plus_in_dminus.sum()))
        if config.selection == "paper":
            # Algorithm 1, lines 7-8: D+ is the top (2α̂ − α̂²) of Γ+, D− the bottom (1 − α̂²) of Γ−.
            plus_in_dplus = _top_fraction(plus_scores, 2 * alpha - alpha**2, highest=True, units=plus.units)
            minus_in_dminus = _top_fraction(minus_scores, 1 - alpha**2, highest=False, units=minus.units)
        else:
            # The reference code: from the full sets, swap the (1 − α̂)²·thrown least Γ+-like of
            # Γ+ and the α̂²·thrown most Γ+-like of Γ− (its expected non-experts of Γ+, experts of Γ−).
            plus_in_dminus = _top_fraction(plus_scores, (1 - alpha) ** 2 * thrown[iteration],
                                           highest=False, at_least=0, units=plus.units)
            minus_in_dplus = _top_fraction(minus_scores, alpha**2 * thrown[iteration],
                                           highest=True, at_least=0, units=minus.units)
            plus_in_dplus, minus_in_dminus = ~plus_in_dminus, ~minus_in_dplus
        trace.append({
            "iteration": iteration + 1, "beta": result.beta, "raw_beta": result.raw_beta, "alpha": alpha,
            "clipped": bool(result.clipped or raw_alpha != alpha),
            "train_plus": sizes[0], "train_minus": sizes[1],
            "scored_plus": len(plus.x), "scored_minus": len(minus.x),
            "classifier_epochs": [r.epochs for r in reports],
            "validation_loss": float(np.mean([r.validation_loss for r in reports])),
            "validation_accuracy": float(np.mean([r.validation_accuracy for r in reports])),
            "held_out_auc": _auc(plus_scores, minus_scores), "estimator_details": result.details,
        })
        progress(f"α̂ {direction}", iteration + 1, config.iterations, alpha=alpha)
    last = trace[-1]
    return {"direction": direction, "alpha": last["alpha"], "beta": last["beta"], "clipped": last["clipped"],
            "trace": trace}


def episode_means(scores: np.ndarray, episode_ids: np.ndarray) -> np.ndarray:
    """Every row's score replaced by the mean score of its episode."""
    _, inverse = np.unique(episode_ids, return_inverse=True)
    return (np.bincount(inverse, weights=scores) / np.bincount(inverse))[inverse]


def _first_rows(episode_ids: np.ndarray) -> np.ndarray:
    """One row index per episode."""
    return np.unique(episode_ids, return_index=True)[1]


def _top_fraction(scores: np.ndarray, fraction: float, highest: bool, at_least: int = 1,
                  units: np.ndarray | None = None) -> np.ndarray:
    """Mask of the ``fraction`` of units with the highest (or lowest) scores.

    A unit is a row, or with ``units`` (one id per row, rows of a unit sharing a score) a
    whole episode: the fraction is then counted in episodes and none is split.
    """
    unit_of = np.arange(len(scores)) if units is None else units
    unit_ids, first = np.unique(unit_of, return_index=True)
    keep = max(at_least, int(round(np.clip(fraction, 0, 1) * len(unit_ids))))
    order = np.argsort(-scores[first] if highest else scores[first], kind="stable")
    return np.isin(unit_of, unit_ids[order[:keep]])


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
        results = estimate(gamma, config, progress)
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
