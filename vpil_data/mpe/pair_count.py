"""The expert ratio α from the pair records of a vague annotation: count, then classify the ties.

Algorithm 1 (:mod:`vpil_data.mpe.algorithm1`) sees Γ+ and Γ− only. A pairwise annotation
records more: which two trajectories were compared, and whether the annotator told them
apart. Under vague feedback (the paper's section 3.2) a pair is decided exactly when one
of its trajectories is an expert's, so with P pairs, D of them decided and T = P − D ties,

    expert trajectories = D + 2·T_EE,          α = (D + 2·T_EE) / 2P,

where T_EE is the number of ties between two experts (the others are ties between two
non-experts). Only T_EE is unknown, and it is a count, not a mixture proportion. A
classifier of expert against the rest is trained on the decided pairs' Γ+ side (experts,
unless the annotator erred) against their Γ− side and the ties (:func:`_held_out_scores`
says why the ties), cross-fitted so every trajectory is scored by a classifier that never saw
its episode; the expert share π of the tied trajectories then follows from the mean
held-out scores (adjusted classify-and-count: mean_T = π·mean_E + (1 − π)·mean_N, with
mean_E and mean_N read off the decided pairs' two sides), and T_EE = round(π̂·T).

Why not Γ± alone: with distinct tiers, the non-expert tiers split unevenly between Γ+ and
Γ− (a decided pair sends its non-expert to Γ−; a tie between two non-expert tiers is split
by a coin), the Γ± classifier learns that split, and BBE's top bin becomes the
over-represented tier of Γ−, whose ratio q_u/q_p is below β: α̂ comes out far too high
(docs/benchmarks.md, "α̂ on pairwise annotations"). Here the non-expert tiers share one
label, and the decided count D, the larger part of α, is exact.

What it assumes, and what the flags say when it does not hold:

- the annotator decides only pairs of an expert and a non-expert. One who also tells
  non-expert tiers apart decides more pairs than that; every decided pair counts as one
  expert, so α̂ comes out high. :func:`pair_flags` compares D with what random pairs of
  α̂·2P experts decide and flags an excess;
- flips (a decided pair sent the wrong way) leave D exact but blur the classifier's two
  reference means, so π̂ and T_EE shrink: α̂ comes out a little low (measured in
  docs/benchmarks.md);
- the decided pairs' two sides must separate (held-out AUC); when they do not, π̂ is noise
  and the flags say so.
"""

from __future__ import annotations

from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

from vpil_data.errors import InputError
from vpil_data.mpe.algorithm1 import INTERVAL_LEVEL, MAX_INTERVAL_WIDTH, GammaSide, auc, balanced_rows
from vpil_data.mpe.classifier import ClassifierConfig, train_classifier

PAIR_CLASSIFIER = ClassifierConfig(hidden=(256, 256), max_train_per_side=2_000)
"""The classifier of the decided pairs' two sides: smaller than the paper's 1000-1000-100-50 Γ±
classifier, since its labels are clean (docs/benchmarks.md measures both)."""
MIN_SEPARATING_AUC = 0.75
"""Below this held-out AUC of the decided pairs' Γ+ side against their Γ− side, the flags say
the tie count is unreliable: unlike Γ+ against Γ−, both sides here are pure under vague
feedback, so a working classifier reaches nearly 1."""
EXCESS_DECIDED_Z = 2.0
"""Decided pairs this many standard deviations above what vague feedback expects of α̂ are flagged."""


@dataclass(frozen=True)
class PairRecords:
    """The pairs of an annotation, one entry per pair.

    Attributes:
        plus_ids: pool episode id of the trajectory each pair sent to Γ+.
        minus_ids: pool episode id of the one it sent to Γ−.
        decided: whether the annotator told the pair apart (False: a tie, split at random).
    """

    plus_ids: np.ndarray
    minus_ids: np.ndarray
    decided: np.ndarray

    def __post_init__(self) -> None:
        if not len(self.plus_ids) == len(self.minus_ids) == len(self.decided):
            raise InputError("pair records: plus, minus and decided must have one entry per pair")


@dataclass(frozen=True)
class PairCountSettings:
    """The knobs of the pair count (no defaults: the ``estimate-alpha`` config holds them).

    Attributes:
        folds: cross-fitting folds over episodes.
        per_episode: transitions drawn from each episode for the classifier (0: all).
        classifier: the expert against non-expert classifier.
        seed: seeds the folds, the rows and the classifier.
    """

    folds: int
    per_episode: int
    classifier: ClassifierConfig
    seed: int


def estimate(gamma_plus: GammaSide, gamma_minus: GammaSide, pairs: PairRecords,
             settings: PairCountSettings) -> dict:
    """α̂ = (D + 2·T̂_EE)/2P from the pair records and held-out scores (module docstring).

    Returns:
        ``alpha``, its ``alpha_interval`` (at :data:`~vpil_data.mpe.algorithm1.INTERVAL_LEVEL`),
        ``clipped`` (no expert found: α̂ is set to 1e-6), the counts (``pairs``,
        ``decided``, ``tied``, ``tied_expert_pairs``), ``tied_expert_share`` (π̂, unclipped),
        the reference means, ``held_out_auc`` of the decided sides, and per episode its
        held-out score.

    Raises:
        InputError: no pairs, an episode of a pair missing from Γ±, non-finite features, or
            too few episodes to cross-fit.
    """
    n_pairs = len(pairs.decided)
    if n_pairs == 0:
        raise InputError("the annotation records no pairs to count (use an Algorithm 1 estimator)")
    episode_ids, features = _episode_rows(gamma_plus, gamma_minus)
    missing = set(pairs.plus_ids.tolist()) | set(pairs.minus_ids.tolist())
    missing -= set(episode_ids.tolist())
    if missing:
        raise InputError(f"pair records name episode {min(missing)}, which is in neither Γ+ nor Γ−")
    rng = np.random.default_rng([settings.seed, 2])
    decided, tied = pairs.decided.astype(bool), ~pairs.decided.astype(bool)
    n_decided, n_tied = int(decided.sum()), int(tied.sum())
    # fewer decided pairs than folds leave a fold's classifier without an expert: ties unclassified
    classified = n_decided >= settings.folds
    scores = _held_out_scores(episode_ids, features, pairs, settings, rng) if classified else {}
    score = lambda ids: np.array([scores[i] for i in ids.tolist()], dtype=np.float64)  # noqa: E731
    if classified:
        expert_side, other_side = score(pairs.plus_ids[decided]), score(pairs.minus_ids[decided])
        tied_scores = np.stack([score(pairs.plus_ids[tied]), score(pairs.minus_ids[tied])], axis=1)
    else:
        expert_side = other_side = np.zeros(0)
        tied_scores = np.zeros((n_tied, 2))
    share = tied_expert_share(expert_side, other_side, tied_scores.reshape(-1))
    tied_experts = int(round(float(np.clip(share, 0, 1)) * n_tied)) if n_tied and np.isfinite(share) else 0
    raw_alpha = (n_decided + 2 * tied_experts) / (2 * n_pairs)
    result = {
        "alpha": max(raw_alpha, 1e-6), "clipped": raw_alpha <= 0, "pairs": n_pairs, "decided": n_decided,
        "tied": n_tied, "tied_expert_pairs": tied_experts, "tied_expert_share": share,
        "mean_score_expert_side": float(expert_side.mean()) if classified else None,
        "mean_score_other_side": float(other_side.mean()) if classified else None,
        "mean_score_tied": float(tied_scores.mean()) if classified and n_tied else None,
        "held_out_auc": auc(expert_side, other_side) if classified else None,
        "episode_scores": {"episode_id": sorted(scores), "score": [scores[i] for i in sorted(scores)]},
    }
    if not classified and n_tied:
        return result | {"alpha_interval": None, "interval_level": INTERVAL_LEVEL}
    return result | count_interval(expert_side, other_side, tied_scores, n_decided)


def tied_expert_share(expert_side: np.ndarray, other_side: np.ndarray, tied: np.ndarray) -> float:
    """π̂ = (mean_T − mean_N)/(mean_E − mean_N): the expert share of the tied trajectories.

    Adjusted classify-and-count (Forman 2008): mean_T = π·mean_E + (1 − π)·mean_N whatever
    the classifier, when the tied experts score like the decided ones and the tied
    non-experts like the decided ones. 0 where there is no tie; NaN where the decided
    sides do not separate in the mean (then π is unidentified).
    """
    if len(tied) == 0:
        return 0.0
    if len(expert_side) == 0:
        return float("nan")
    gap = float(expert_side.mean() - other_side.mean())
    return (float(tied.mean()) - float(other_side.mean())) / gap if gap > 0 else float("nan")


def count_interval(expert_side: np.ndarray, other_side: np.ndarray, tied: np.ndarray, n_decided: int) -> dict:
    """Normal interval of α̂ at :data:`~vpil_data.mpe.algorithm1.INTERVAL_LEVEL` (the delta method).

    D and T are exact, so only T̂_EE = T·π̂ varies, through the three means it is made of.
    Which ties are the experts' is fixed (the realised α is a property of *this*
    annotation, not of a population), so the tied mean varies only by the scores' spread
    within each kind, read off the decided sides: Var(mean_T) = (π̂σ_E² + (1 − π̂)σ_N²)/2T,
    Var(mean_E) = σ_E²/D, Var(mean_N) = σ_N²/D, and with g = mean_E − mean_N,

        Var(T̂_EE) = (T/g)² · (Var(mean_T) + π̂²·Var(mean_E) + (1 − π̂)²·Var(mean_N)).

    The ends are rounded to whole counts of T_EE, as α̂ is.
    """
    n_tied, n_pairs = len(tied), n_decided + len(tied)
    share = tied_expert_share(expert_side, other_side, tied.reshape(-1))
    if not n_tied:  # nothing estimated: α is the count
        low = high = 0.0
    elif not np.isfinite(share) or n_decided < 2:
        return {"alpha_interval": None, "interval_level": INTERVAL_LEVEL}
    else:
        pi = float(np.clip(share, 0, 1))
        var_expert, var_other = expert_side.var(ddof=1), other_side.var(ddof=1)
        gap = float(expert_side.mean() - other_side.mean())
        variance = (n_tied / gap) ** 2 * ((pi * var_expert + (1 - pi) * var_other) / (2 * n_tied)
                                          + pi**2 * var_expert / n_decided + (1 - pi) ** 2 * var_other / n_decided)
        z = NormalDist().inv_cdf(0.5 + INTERVAL_LEVEL / 2)
        centre, half = share * n_tied, z * float(np.sqrt(variance))
        low, high = (float(np.clip(round(v), 0, n_tied)) for v in (centre - half, centre + half))
    return {"alpha_interval": [max((n_decided + 2 * low) / (2 * n_pairs), 1e-6), (n_decided + 2 * high) / (2 * n_pairs)],
            "interval_level": INTERVAL_LEVEL}


def pair_flags(result: dict) -> list[str]:
    """Warnings on :func:`estimate`'s result, each a sentence that says what to do."""
    flags = []
    if result["clipped"]:
        flags.append("no pair was decided, so no expert was found: α̂ is a guess (annotate more pairs)")
    if result["tied"] and not np.isfinite(result["tied_expert_share"]):
        why = ("the decided pairs' two sides do not separate" if result["held_out_auc"] is not None else
               "fewer pairs were decided than there are cross-fitting folds")
        flags.append(f"{why}, so the ties were not classified: α̂ counts the decided pairs only (annotate more "
                     "pairs, or use more distinct tiers)")
    auc_value = result["held_out_auc"]
    if auc_value is not None and result["tied"] and auc_value < MIN_SEPARATING_AUC:
        flags.append(f"the decided pairs' Γ+ and Γ− sides barely separate (held-out AUC {auc_value:.2f} < "
                     f"{MIN_SEPARATING_AUC}), so the count of expert ties is close to a guess: annotate more "
                     "pairs, or use more distinct tiers")
    excess = excess_decided(result["decided"], result["pairs"], result["alpha"])
    if excess > EXCESS_DECIDED_Z:
        flags.append(f"{result['decided']} of {result['pairs']} pairs were decided, {excess:.1f} standard "
                     f"deviations more than random pairs with α = {result['alpha']:.3f} decide under vague "
                     "feedback: the annotator may tell non-expert tiers apart, which the count reads as "
                     "experts; compare with --estimator bbe (Γ± alone)")
    interval = result["alpha_interval"]
    if interval is not None and interval[1] - interval[0] > max(MAX_INTERVAL_WIDTH, result["alpha"]):
        flags.append(f"the {result['interval_level']:.0%} interval of α̂ = {result['alpha']:.3f}, "
                     f"[{interval[0]:.3f}, {interval[1]:.3f}], is wider than {MAX_INTERVAL_WIDTH} and than α̂ "
                     "itself: annotate more pairs, or use more distinct tiers")
    return flags


def is_guess(result: dict) -> bool:
    """Whether α̂ is close to a guess: no decided pair, or ties left unclassified, or the decided
    pairs' sides barely separate (what COMPILER-E refuses)."""
    auc_value = result["held_out_auc"]
    return bool(result["clipped"] or (result["tied"] and (not np.isfinite(result["tied_expert_share"])
                                                          or auc_value is None or auc_value < MIN_SEPARATING_AUC)))


def excess_decided(n_decided: int, n_pairs: int, alpha: float) -> float:
    """How many standard deviations D lies above the mixed pairs of P random pairs with α·2P experts.

    A pair of two draws without replacement from 2P trajectories of which K = α·2P are
    experts is mixed with probability p = 2K(2P − K)/(2P(2P − 1)); D is taken as
    Binomial(P, p), which overstates the spread of a random matching a little (so the flag errs
    on the quiet side).
    """
    n = 2 * n_pairs
    experts = alpha * n
    p = 2 * experts * (n - experts) / (n * (n - 1)) if n > 1 else 0.0
    spread = np.sqrt(max(n_pairs * p * (1 - p), 1e-12))
    return float((n_decided - n_pairs * p) / spread)


def _episode_rows(gamma_plus: GammaSide, gamma_minus: GammaSide) -> tuple[np.ndarray, np.ndarray]:
    """Per row, its pool episode id and concat(s, a): every episode of Γ± once (a copy of an
    episode, on the same side or the other, holds the same rows)."""
    ids = np.concatenate([gamma_plus.episode_ids, gamma_minus.episode_ids])
    features = np.concatenate([gamma_plus.features, gamma_minus.features])
    if not np.isfinite(features).all():
        raise InputError("Γ± holds non-finite observations or actions")
    # trajectory numbers are per side: number Γ−'s after Γ+'s so every copy has its own
    minus_copies = gamma_minus.trajectories + (gamma_plus.trajectories.max() + 1 if len(gamma_plus.trajectories) else 0)
    copy_of = np.concatenate([gamma_plus.trajectories, minus_copies])
    # keep, for each episode id, the rows of its first copy
    first_copy = {}
    for episode, copy in zip(ids.tolist(), copy_of.tolist()):
        first_copy.setdefault(episode, copy)
    keep = np.array([first_copy[e] == c for e, c in zip(ids.tolist(), copy_of.tolist())])
    return ids[keep], features[keep]


def _stratified_folds(episodes: np.ndarray, positives: set[int], folds: int, rng: np.random.Generator) -> dict[int, int]:
    """Per episode its cross-fitting fold: the decided pairs' Γ+ episodes dealt round the folds
    first, then the others, so every fold's classifier has positives when D ≥ folds."""
    if len(episodes) < folds:
        raise InputError(f"the pairs need at least {folds} episodes to cross-fit, got {len(episodes)}")
    first = rng.permutation([e for e in episodes.tolist() if e in positives]).tolist()
    rest = rng.permutation([e for e in episodes.tolist() if e not in positives]).tolist()
    return {episode: k % folds for k, episode in enumerate(first + rest)}


def _held_out_scores(episode_ids: np.ndarray, features: np.ndarray, pairs: PairRecords,
                     settings: PairCountSettings, rng: np.random.Generator) -> dict[int, float]:
    """Per episode, the mean P(expert | s, a) of its drawn rows, from the classifier fitted on the
    other folds: the decided pairs' Γ+ side against everything else (a repeated episode weighs
    per pair).

    The tied trajectories are negatives too, though some are experts: the decided pairs'
    non-experts are few (nine at α = 0.1, N = 100) and may miss a tier, which the classifier
    would then score as it pleased; among the ties, the experts are the smaller part
    (α²/(α² + (1 − α)²) at most 1/2), and they are scored by the same kind of classifier as the
    decided experts they are counted against."""
    rows = balanced_rows(episode_ids, settings.per_episode, rng)
    ids, x = episode_ids[rows], features[rows]
    decided = pairs.decided.astype(bool)
    fold_of = _stratified_folds(np.unique(ids), set(pairs.plus_ids[decided].tolist()), settings.folds, rng)
    fold = np.array([fold_of[e] for e in ids.tolist()], dtype=np.int64)
    rows_of = {e: np.flatnonzero(ids == e) for e in np.unique(ids).tolist()}
    scores: dict[int, float] = {}
    for k in range(settings.folds):
        train = lambda ids: [rows_of[e] for e in ids.tolist() if fold_of[e] != k]  # noqa: E731
        positive = train(pairs.plus_ids[decided])
        negative = train(np.concatenate([pairs.minus_ids[decided], pairs.plus_ids[~decided], pairs.minus_ids[~decided]]))
        if not positive or not negative:
            raise InputError(f"cross-fitting fold {k + 1} of {settings.folds} has no decided pair to train on: "
                             "annotate more pairs, or use fewer folds")
        model, _ = train_classifier(x[np.concatenate(positive)], x[np.concatenate(negative)], settings.classifier, rng)
        held_out = np.flatnonzero(fold == k)
        held_scores = model.score(x[held_out])
        if not np.isfinite(held_scores).all():
            raise InputError("the classifier produced non-finite scores")
        for episode in np.unique(ids[held_out]).tolist():
            scores[episode] = float(held_scores[ids[held_out] == episode].mean())
    return scores
