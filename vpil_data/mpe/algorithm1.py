"""Algorithm 1 of the paper (COMPILER-E): the expert ratio α from Γ+ and Γ− alone, on arrays.

Named after the paper's listing, which :func:`estimate` implements (lines 7-8 are the
``paper`` selection below): "alpha" alone would shadow every local α in its callers. It
sees plain arrays (:class:`GammaSide`) and plain settings (:class:`AlphaSettings`) and
returns plain dicts, so it imports no kind, artifact, stage or report (``mpe`` is a floor
below them): the ``estimate-alpha`` stage (:mod:`vpil_data.stages.estimate_alpha`) turns
an annotation's Γ± into these arrays, its config into the settings, and writes what comes
back.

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
more than 2α − α² expert data. So every trajectory contributes the same number of
transitions (``per_episode``, drawn uniformly from its steps), which makes the
transition-level mixture proportions the trajectory-level ones the estimator inverts.

The unit is the *trajectory*, not the pool episode: the paper's expected-mode protocol
samples with replacement, so a side may hold one episode twice (two trajectories, each
drawn, weighed and selected on its own) and an expert episode may sit in both Γ+ and Γ−.
Trajectories are numbered by the rank of (episode id, trajectory), so with unique ids
the numbering is the episode-id order. Cross-fitting folds stay keyed by episode id: the
copies of an episode share a fold, so no classifier scores a trajectory it trained on.

``score_level="episode"`` goes one step further: the estimator sees one score per
trajectory, the mean of its transitions' held-out scores, and the selection keeps or
drops whole trajectories. The mixture structure is the same (Γ+ and Γ− are mixtures of
expert and non-expert *trajectories*), but the irreducibility MPE needs (a region that
only the component reaches) holds far better for whole trajectories than for single
(s, a): a hopper's first steps look alike whoever controls it. (The stage's defaults and
named protocols, :data:`vpil_data.stages.estimate_alpha.PROTOCOLS`, say which settings
were measured best.)

Every α̂ comes with a percentile bootstrap interval over trajectories
(:func:`bootstrap_interval`), and :func:`alpha_flags` warns when Γ+ and Γ− barely
separate or the interval is wide.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from functools import cached_property, partial
from typing import Any, Callable, Mapping

import numpy as np

from vpil_data.errors import InputError
from vpil_data.mpe import ESTIMATORS, MPEResult
from vpil_data.mpe.classifier import ClassifierConfig, train_classifier

DIRECTIONS = ("under", "over")
SELECTIONS = ("paper", "reference")
SCORE_LEVELS = ("transition", "episode")

ESTIMATOR_OPTIONS: Mapping[tuple[str, str], Mapping[str, Any]] = {
    # the reference code's over direction reads BBE_estimator's second value, the lower bound
    ("bbe-reference", "over"): {"reference_bound": "lower"},
}
"""Per (estimator, direction), options passed to the estimator beyond its defaults."""

INTERVAL_LEVEL = 0.95
"""Coverage of the bootstrap interval of α̂."""
MIN_SEPARATING_AUC = 0.55
"""Below this held-out AUC of Γ+ against Γ−, the flags say the two barely separate. Low on
purpose: both sides are mixtures, so even a perfect expert detector reaches only
0.5 + α(1 − α) in the paper's model (0.59 at α = 0.1)."""
MAX_INTERVAL_WIDTH = 0.2
"""An α̂ interval wider than this *and* wider than α̂ itself is flagged as loose. The
relative part keeps the flag meaningful: on Hopper's 100-trajectory annotations every
interval at α ≥ 0.3 is 0.22–0.34 wide (and holds α), which says α̂ is known to about ±30 %,
while at α = 0.1 an interval as wide as 0.4 says nothing useful about α."""

Progress = Callable[..., None]
"""Called as ``progress(task, completed, total, alpha=...)`` after every iteration (a stage's progress fits)."""


@dataclass(frozen=True)
class GammaSide:
    """One of Γ+ and Γ− as Algorithm 1 reads it, one row per transition.

    Attributes:
        features: concat(s, a) of every row (float64, what the classifier sees).
        episode_ids: pool episode id of every row (keys the cross-fitting folds).
        trajectories: which trajectory of the side every row belongs to: an episode drawn
            twice into a side is two trajectories, each weighed and selected on its own.
    """

    features: np.ndarray
    episode_ids: np.ndarray
    trajectories: np.ndarray


@dataclass(frozen=True)
class AlphaSettings:
    """The knobs of Algorithm 1 (no defaults: the ``estimate-alpha`` config is where they live).

    Attributes:
        estimator: mixture-proportion estimator, a key of :data:`vpil_data.mpe.ESTIMATORS`.
        directions: some of :data:`DIRECTIONS`, each estimated on its own; the first is the reported α̂.
        iterations: I, rounds of classifier training and data selection.
        folds: cross-fitting folds (episodes are split into this many).
        selection: data-selection schedule, one of :data:`SELECTIONS` (module docstring).
        per_episode: transitions drawn from each trajectory; 0 uses every transition as it is.
        score_level: one of :data:`SCORE_LEVELS`: what the estimator sees (module docstring).
        classifier: the Γ+ vs Γ− classifier.
        bootstrap_resamples: resamples of the α̂ interval (:func:`bootstrap_interval`); 0 reports none.
        seed: seeds the split, the subsets, the classifier and the bootstrap.
    """

    estimator: str
    directions: tuple[str, ...]
    iterations: int
    folds: int
    selection: str
    per_episode: int
    score_level: str
    classifier: ClassifierConfig
    bootstrap_resamples: int
    seed: int

    def validate(self) -> None:
        # the messages name the CLI's flags: the stage's config validates through here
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
        if self.bootstrap_resamples < 0:
            raise InputError(f"--bootstrap must be non-negative, got {self.bootstrap_resamples}")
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


def shared_folds(plus_ids: np.ndarray, plus_fold: np.ndarray, minus_ids: np.ndarray,
                 minus_fold: np.ndarray) -> np.ndarray:
    """Γ−'s folds with every episode that Γ+ holds too moved to its fold in Γ+.

    The paper's expected protocol draws both sides with replacement from the same
    trajectories, so most non-expert episodes sit on both sides; folded apart, a classifier
    would score in Γ− an episode it was trained on as Γ+ (and the other way round), which
    drives the held-out AUC below 0.5. Where the sides share nothing this changes nothing.
    """
    fold_in_plus = dict(zip(plus_ids.tolist(), plus_fold.tolist()))
    return np.array([fold_in_plus.get(i, f) for i, f in zip(minus_ids.tolist(), minus_fold.tolist())], dtype=np.int64)


def trajectory_units(episode_ids: np.ndarray, trajectories: np.ndarray) -> np.ndarray:
    """Per row, its trajectory's number: the rank of (episode id, trajectory).

    An episode drawn twice into a side is two trajectories; where ids are unique the
    numbers follow the episode ids, so every ``np.unique`` over them keeps its order.
    """
    return np.unique(np.stack([episode_ids, trajectories], axis=1), axis=0, return_inverse=True)[1].reshape(-1)


def balanced_rows(trajectories: np.ndarray, per_episode: int, rng: np.random.Generator) -> np.ndarray:
    """Row indices drawing ``per_episode`` transitions from every trajectory (all rows if 0).

    Without replacement where a trajectory is long enough, with replacement where it is
    shorter, so every trajectory carries the same weight.
    """
    if per_episode == 0:
        return np.arange(len(trajectories))
    rows = []
    for trajectory in np.unique(trajectories):
        own = np.flatnonzero(trajectories == trajectory)
        rows.append(np.sort(rng.choice(own, per_episode, replace=len(own) < per_episode)))
    return np.concatenate(rows)


@dataclass(frozen=True)
class _Side:
    """One of Γ+ and Γ− as the estimator uses it: the drawn rows, their trajectories and folds."""

    x: np.ndarray  # concat(s, a) of the drawn rows
    episodes: np.ndarray  # pool episode id of every row (keys the folds)
    trajectories: np.ndarray  # trajectory number of every row (the unit: trajectory_units)
    fold: np.ndarray  # cross-fitting fold of every row
    by_trajectory: bool  # score_level "episode": the estimator sees, and selection counts, whole trajectories

    @property
    def units(self) -> np.ndarray | None:
        """Per row, the unit of selection: its trajectory, or None (the row itself)."""
        return self.trajectories if self.by_trajectory else None

    @cached_property
    def seen(self) -> np.ndarray | slice:
        """The rows whose scores the estimator sees: one per trajectory, or all."""
        return _first_rows(self.trajectories) if self.by_trajectory else slice(None)

    @cached_property
    def seen_by_trajectory(self) -> list[np.ndarray]:
        """The seen rows grouped by trajectory, in trajectory order (what the bootstrap resamples)."""
        seen = np.arange(len(self.x))[self.seen]
        owner = self.trajectories[seen]
        order = np.argsort(owner, kind="stable")
        return np.split(seen[order], np.flatnonzero(np.diff(owner[order])) + 1)

    def rows_per_trajectory(self, mask: np.ndarray) -> list[int]:
        """How many of each trajectory's drawn rows ``mask`` holds."""
        return np.bincount(self.trajectories, weights=mask, minlength=self.trajectories.max() + 1).astype(int).tolist()

    def description(self) -> dict:
        """Per trajectory (in number order) its episode id and drawn rows: what the selection record counts."""
        return {"episode_id": self.episodes[_first_rows(self.trajectories)].tolist(),
                "drawn_rows": self.rows_per_trajectory(np.ones(len(self.x)))}


def estimate(gamma_plus: GammaSide, gamma_minus: GammaSide, settings: AlphaSettings,
             progress: Progress | None = None) -> list[dict]:
    """Run Algorithm 1 in each of ``settings.directions``; per direction α̂, β̂, its interval and the trace.

    Iteration 1 fits Γ+ against Γ− whatever the direction, so its classifiers and scores are
    shared: there the directions are two readings of the same scores (eq. 7); from
    iteration 2 on they differ, since each selects data by its own α̂.

    Raises:
        InputError: invalid settings, non-finite features or scores, or a side with fewer
            episodes than folds.
    """
    settings.validate()
    # One random stream for every direction (the one `under` has always drawn from), so a
    # direction's estimate does not depend on which others were asked for.
    rng = np.random.default_rng([settings.seed, 0])
    drawn = [_draw_rows(side, name, settings.per_episode, rng)
             for side, name in ((gamma_plus, "Γ+"), (gamma_minus, "Γ−"))]
    # Folds only after both sides' rows: the order of draws that keeps earlier artifacts reproducible.
    plus_fold, minus_fold = (episode_folds(episodes, settings.folds, rng) for _, episodes, _ in drawn)
    minus_fold = shared_folds(drawn[0][1], plus_fold, drawn[1][1], minus_fold)
    plus, minus = (_Side(x, episodes, trajectories, fold, settings.score_level == "episode")
                   for (x, episodes, trajectories), fold in zip(drawn, (plus_fold, minus_fold)))
    first = _cross_fit(plus, minus, _full_sets(plus, minus), settings, rng)
    return [_run_direction(plus, minus, settings, direction, first, copy.deepcopy(rng), progress)
            for direction in settings.directions]


def _draw_rows(side: GammaSide, name: str, per_episode: int,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """concat(s, a), episode ids and trajectory numbers of ``per_episode`` rows drawn from every trajectory."""
    x = side.features
    if not np.isfinite(x).all():
        raise InputError(f"{name} holds non-finite observations or actions")
    trajectories = trajectory_units(side.episode_ids, side.trajectories)
    rows = balanced_rows(trajectories, per_episode, rng)
    return x[rows], side.episode_ids[rows], trajectories[rows]


def _full_sets(plus: _Side, minus: _Side) -> tuple[np.ndarray, ...]:
    """D+ = Γ+ and D− = Γ−, as the masks of :func:`_cross_fit`."""
    return (np.ones(len(plus.x), bool), np.ones(len(minus.x), bool),
            np.zeros(len(minus.x), bool), np.zeros(len(plus.x), bool))


def _cross_fit(plus: _Side, minus: _Side, masks: tuple[np.ndarray, ...], settings: AlphaSettings,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list]:
    """Held-out scores of every row: each fold scored by a classifier fitted on the others.

    ``masks``: which rows of Γ+ are in D+, of Γ− in D−, of Γ− in D+ and of Γ+ in D− (the
    reference schedule swaps some rows between the sides).
    """
    plus_in_dplus, minus_in_dminus, minus_in_dplus, plus_in_dminus = masks
    plus_scores, minus_scores, reports = np.empty(len(plus.x)), np.empty(len(minus.x)), []
    for fold in range(settings.folds):
        outside_plus, outside_minus = plus.fold != fold, minus.fold != fold
        model, report = train_classifier(
            np.concatenate([plus.x[plus_in_dplus & outside_plus], minus.x[minus_in_dplus & outside_minus]]),
            np.concatenate([minus.x[minus_in_dminus & outside_minus], plus.x[plus_in_dminus & outside_plus]]),
            settings.classifier, rng)
        plus_scores[~outside_plus], minus_scores[~outside_minus] = (
            model.score(plus.x[~outside_plus]), model.score(minus.x[~outside_minus]))
        reports.append(report)
    if not (np.isfinite(plus_scores).all() and np.isfinite(minus_scores).all()):
        raise InputError("the classifier produced non-finite scores")
    if plus.by_trajectory:  # every row carries its trajectory's mean score
        plus_scores = trajectory_means(plus_scores, plus.trajectories)
        minus_scores = trajectory_means(minus_scores, minus.trajectories)
    return plus_scores, minus_scores, reports


def _estimate_beta(plus_scores: np.ndarray, minus_scores: np.ndarray, settings: AlphaSettings,
                   direction: str) -> MPEResult:
    """Eq. 4-6: β̂, the weight of the direction's component inside its mixture, from seen scores."""
    estimator = partial(ESTIMATORS[settings.estimator], **ESTIMATOR_OPTIONS.get((settings.estimator, direction), {}))
    if direction == "under":  # component Γ−: "looks like Γ−" is 1 − f
        return estimator(1 - minus_scores, 1 - plus_scores)
    return estimator(plus_scores, minus_scores)  # component Γ+


def _clipped_alpha(beta: float, direction: str) -> tuple[float, float]:
    """Eq. 7's α̂, raw and clipped to (0, 1]."""
    raw_alpha = alpha_from_beta(beta, direction)
    return raw_alpha, float(np.clip(raw_alpha, 1e-6, 1.0))


def _run_direction(plus: _Side, minus: _Side, settings: AlphaSettings, direction: str, first: tuple,
                   rng: np.random.Generator, progress: Progress | None) -> dict:
    """Algorithm 1 in one direction, from the shared first iteration's scores."""
    plus_in_dplus, minus_in_dminus, minus_in_dplus, plus_in_dminus = _full_sets(plus, minus)
    thrown = np.linspace(0.1, 0.5, settings.iterations)
    trace = []
    for iteration in range(settings.iterations):
        masks = (plus_in_dplus, minus_in_dminus, minus_in_dplus, plus_in_dminus)
        plus_scores, minus_scores, reports = first if iteration == 0 else _cross_fit(plus, minus, masks, settings, rng)
        result = _estimate_beta(plus_scores[plus.seen], minus_scores[minus.seen], settings, direction)
        raw_alpha, alpha = _clipped_alpha(result.beta, direction)
        sizes = (int(plus_in_dplus.sum() + minus_in_dplus.sum()), int(minus_in_dminus.sum() + plus_in_dminus.sum()))
        if settings.selection == "paper":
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
            "held_out_auc": auc(plus_scores, minus_scores), "estimator_details": result.details,
            # What this α̂ selects (the next iteration's training sets): per trajectory of each
            # side, in number order, how many of its drawn rows go to D+ and to D−.
            "selection": {
                "d_plus": {"plus": plus.rows_per_trajectory(plus_in_dplus),
                           "minus": minus.rows_per_trajectory(minus_in_dplus)},
                "d_minus": {"plus": plus.rows_per_trajectory(plus_in_dminus),
                            "minus": minus.rows_per_trajectory(minus_in_dminus)},
            },
        })
        if progress is not None:
            progress(f"α̂ {direction}", iteration + 1, settings.iterations, alpha=alpha)
    last = trace[-1]
    interval = bootstrap_interval(plus, minus, plus_scores, minus_scores, settings, direction)
    return {"direction": direction, "alpha": last["alpha"], "beta": last["beta"], "clipped": last["clipped"],
            **interval, "trajectories": {"plus": plus.description(), "minus": minus.description()}, "trace": trace}


def bootstrap_interval(plus: _Side, minus: _Side, plus_scores: np.ndarray, minus_scores: np.ndarray,
                       settings: AlphaSettings, direction: str) -> dict:
    """Percentile interval of α̂ from ``settings.bootstrap_resamples`` resamples of trajectories.

    Each resample draws each side's trajectories with replacement, keeps their held-out
    scores (the last iteration's) fixed, and re-runs the MPE estimator and eq. 7. Cheap,
    since no classifier is refitted — one MPE estimate per resample — but so the interval
    leaves out the classifier's own variability. Seeded from ``settings.seed`` on a stream
    of its own, so the estimate itself draws what it always drew.

    Returns:
        ``alpha_interval`` ([low, high] at :data:`INTERVAL_LEVEL`, None without resamples),
        ``interval_level``, ``bootstrap_resamples`` and ``bootstrap_failures`` (resamples
        on which the estimator found no estimate, left out).
    """
    rng = np.random.default_rng([settings.seed, 1])
    alphas, failures = [], 0
    for _ in range(settings.bootstrap_resamples):
        plus_rows, minus_rows = (
            np.concatenate([groups[i] for i in rng.integers(len(groups), size=len(groups))])
            for groups in (plus.seen_by_trajectory, minus.seen_by_trajectory))
        try:
            result = _estimate_beta(plus_scores[plus_rows], minus_scores[minus_rows], settings, direction)
        except InputError:  # e.g. BBE finds no usable threshold on a degenerate resample
            failures += 1
            continue
        alphas.append(_clipped_alpha(result.beta, direction)[1])
    tail = 100 * (1 - INTERVAL_LEVEL) / 2
    interval = np.percentile(alphas, [tail, 100 - tail]).tolist() if alphas else None
    return {"alpha_interval": interval, "interval_level": INTERVAL_LEVEL,
            "bootstrap_resamples": settings.bootstrap_resamples, "bootstrap_failures": failures}


def alpha_flags(results: list[dict]) -> list[str]:
    """Warnings on :func:`estimate`'s results, each a sentence that says what to do."""
    flags = [f"{r['direction']}: estimate outside (0, 1] was clipped" for r in results if r["clipped"]]
    first_auc = results[0]["trace"][0]["held_out_auc"]  # iteration 1: Γ+ against Γ−, shared by the directions
    if first_auc < MIN_SEPARATING_AUC:
        flags.append(f"Γ+ and Γ− barely separate (held-out AUC {first_auc:.2f} < {MIN_SEPARATING_AUC}), so α̂ is "
                     "close to a guess: annotate more trajectories, or draw the pool from more distinct tiers")
    for r in results:
        if r["alpha_interval"] is None:
            continue
        low, high = r["alpha_interval"]
        if high - low > max(MAX_INTERVAL_WIDTH, r["alpha"]):
            flags.append(f"{r['direction']}: the {r['interval_level']:.0%} interval of α̂ = {r['alpha']:.3f}, "
                         f"[{low:.3f}, {high:.3f}], is wider than {MAX_INTERVAL_WIDTH} and than α̂ itself: "
                         "annotate more trajectories, or use more distinct tiers")
    return flags


def is_guess(results: list[dict]) -> bool:
    """Whether α̂ is close to a guess: clipped, or Γ+ and Γ− barely separate (what COMPILER-E refuses)."""
    return bool(results[0]["clipped"] or results[0]["trace"][0]["held_out_auc"] < MIN_SEPARATING_AUC)


def trajectory_means(scores: np.ndarray, trajectories: np.ndarray) -> np.ndarray:
    """Every row's score replaced by the mean score of its trajectory."""
    _, inverse = np.unique(trajectories, return_inverse=True)
    return (np.bincount(inverse, weights=scores) / np.bincount(inverse))[inverse]


def _first_rows(units: np.ndarray) -> np.ndarray:
    """One row index per unit (trajectory), in unit order."""
    return np.unique(units, return_index=True)[1]


def _top_fraction(scores: np.ndarray, fraction: float, highest: bool, at_least: int = 1,
                  units: np.ndarray | None = None) -> np.ndarray:
    """Mask of the ``fraction`` of units with the highest (or lowest) scores.

    A unit is a row, or with ``units`` (one id per row, rows of a unit sharing a score) a
    whole trajectory: the fraction is then counted in trajectories and none is split.
    """
    unit_of = np.arange(len(scores)) if units is None else units
    unit_ids, first = np.unique(unit_of, return_index=True)
    keep = max(at_least, int(round(np.clip(fraction, 0, 1) * len(unit_ids))))
    order = np.argsort(-scores[first] if highest else scores[first], kind="stable")
    return np.isin(unit_of, unit_ids[order[:keep]])


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Area under the ROC curve of positive vs negative scores (Mann-Whitney U)."""
    ranks = np.argsort(np.argsort(np.concatenate([positive, negative]), kind="stable"), kind="stable") + 1
    return float((ranks[: len(positive)].sum() - len(positive) * (len(positive) + 1) / 2) / (len(positive) * len(negative)))
