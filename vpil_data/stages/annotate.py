"""Stage 3: vague pairwise annotation of a pool into Γ+ and Γ− (paper, sections 3.2 and 6.1).

Simulated annotator (``mode="pairwise"``, the paper's process): draw a demonstration pool
of N trajectories, a fraction α from the expert tier and the rest from the non-expert
tiers; pair them at random; a pair with one expert and one non-expert sends the expert to
Γ+ (the non-expert with probability ``flip_rate``: annotator error), a pair from the same
source is split at random. In the i.i.d. model this puts a fraction 2α − α² of experts in
Γ+ and α² in Γ− (Theorem 2). ``mode="expected"`` is the paper's dataset-generation
process as section 6.1 prints it: with D+ the αN expert and D− the (1 − α)N non-expert
trajectories of the drawn pool,

    Γ+ = sample(D+, (2α − α²)N) ∪ sample(D−, (1 − α)²N),
    Γ− = sample(D+, α²N) ∪ sample(D−, (1 − α²)N),

N trajectories on each side drawn with replacement (so a trajectory can appear more than
once, and on both sides; each copy counts as a trajectory of its own downstream).
``mode="expected-split"`` keeps the drawn pool's N trajectories, each once, split N/2 per
side with the expected expert counts rounded (no trajectory repeats, but at N = 100 and
α = 0.1 Γ− then holds no expert at all). Human labels (``labels``) replace
the simulated verdicts: a decided pair sends the better episode to Γ+, a tie is split at
random. Several annotators' files are combined into one verdict per pair
(:func:`vpil_data.formats.labels.combine_labels`: the majority, else a tie) and their
agreement (Cohen's κ, :mod:`vpil_data.agreement`) is recorded in the metrics.

The artifact keeps Γ± and the pair records in ``gamma.parquet`` and ``pairs.parquet``, and
the ground truth apart in ``truth.json``; :meth:`vpil_data.kinds.Annotation.gamma`, what
estimators and learners read, never opens it.
"""

from __future__ import annotations

import hashlib
import math
import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Collection, Sequence

import numpy as np

import vpil_schemas
from vpil_data.agreement import Agreement, pairwise_agreement
from vpil_data.artifacts.store import Draft, Store
from vpil_data.errors import InputError
from vpil_data.feedback import Pair, expected_fractions, expected_sample, expected_split, simulate_pairs
from vpil_data.formats.labels import Label, combine_labels, read_label_bytes, read_label_files, read_labels
from vpil_data.formats.tables import write_table
from vpil_data.kinds import EXPERT, Annotation, Pool
from vpil_data.kinds.annotation import GAMMA_FILE, PAIRS_FILE, TRUTH_FILE
from vpil_data.stages.base import Progress, StageResult, config_dict, find_or_create, no_progress

MODES = ("pairwise", "expected", "expected-split")
FIXED_SIZE_MODES = ("expected", "expected-split")
"""The modes whose Γ+ holds the same number of trajectories at every α (N, N/2)."""


@dataclass(frozen=True)
class AnnotateConfig:
    """Settings of ``vpil annotate``.

    Attributes:
        pool: ref of the pool artifact.
        alpha: expert ratio α of the drawn demonstration pool, in (0, 1) (simulated only).
        n_trajectories: N, the size of the drawn pool (even; N/2 pairs).
        mode: ``pairwise`` (random pairs, the paper's annotator), ``expected`` (the paper's
            dataset-generation formula: N per side with the expected counts, drawn with
            replacement) or ``expected-split`` (the drawn N split N/2 per side with the
            expected counts, each trajectory once).
        flip_rate: probability ε that the annotator gets a distinguishable pair wrong.
        non_expert_mix: weights of the non-expert tiers in the drawn pool (default equal).
        labels: a human label file (JSONL or CSV), or several (``--labels`` repeated: one
            per annotator, combined into one verdict per pair, the majority else a tie, and
            Cohen's κ measured between them); replaces the simulated annotator.
        labels_sha256: content hash of ``labels``, one per file (set by :func:`run`, so a
            changed file is a new artifact).
        seed: seeds the draw, the pairing, the flips and the random split of ties.
        name: the artifact's name (default: the pool's name ending in ``-annotation``).
    """

    pool: str
    alpha: float | None = None
    n_trajectories: int = 100
    mode: str = field(default="pairwise", metadata={"choices": MODES})
    flip_rate: float = 0.0
    non_expert_mix: tuple[float, ...] | None = None
    labels: str | tuple[str, ...] | None = None
    labels_sha256: str | tuple[str, ...] | None = None
    seed: int = 0
    name: str | None = None

    def validate(self) -> None:
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        if label_paths(self.labels):
            if self.alpha is not None:
                raise InputError("give either --alpha (simulated annotator) or --labels (human labels), not both")
            return
        if self.alpha is None:
            raise InputError("annotate needs --alpha (simulated annotator) or --labels FILE (human labels)")
        if not 0 < self.alpha < 1:
            detail = " (α = 1 leaves no non-expert to compare with)" if self.alpha == 1 else ""
            raise InputError(f"--alpha must be inside (0, 1), got {self.alpha}{detail}")
        if self.mode not in MODES:
            raise InputError(f"unknown --mode {self.mode!r}: use {', '.join(MODES)}")
        if self.n_trajectories < 2 or self.n_trajectories % 2:
            raise InputError(f"--n-trajectories must be an even number >= 2, got {self.n_trajectories}")
        expert_count(self.alpha, self.n_trajectories)
        if not 0 <= self.flip_rate <= 1:
            raise InputError(f"--flip-rate must be in [0, 1], got {self.flip_rate}")
        if self.non_expert_mix is not None and (not all(math.isfinite(w) and w >= 0 for w in self.non_expert_mix)
                                                or sum(self.non_expert_mix) <= 0):
            raise InputError("--non-expert-mix weights must be finite, non-negative and not all zero")


def _largest_remainder(total: int, weights: list[float]) -> list[int]:
    """Split ``total`` into integer parts proportional to ``weights``."""
    shares = np.asarray(weights, dtype=float) / sum(weights) * total
    counts = np.floor(shares).astype(int)
    for i in np.argsort(-(shares - counts), kind="stable")[: total - counts.sum()]:
        counts[i] += 1
    return counts.tolist()


def expert_count(alpha: float, n: int) -> int:
    """``round(α n)``, the expert trajectories of a drawn pool of N = ``n``; an error unless 1 to N − 1."""
    n_expert = int(round(alpha * n))
    if n_expert < 1 or n_expert >= n:
        raise InputError(f"α = {alpha} with N = {n} gives {n_expert} expert trajectories; need between 1 and N − 1")
    return n_expert


def draw_pool(episodes: list[dict], alpha: float, n: int, mix: tuple[float, ...] | None,
              rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Draw ``round(α n)`` expert and the rest non-expert episode ids (without replacement)."""
    by_tier: dict[str, list[int]] = {}
    for row in episodes:
        by_tier.setdefault(row["tier"], []).append(row["id"])
    non_expert_tiers = sorted(t for t in by_tier if t != EXPERT)
    if EXPERT not in by_tier or not non_expert_tiers:
        raise InputError("the pool needs an expert tier and at least one non-expert tier")
    n_expert = expert_count(alpha, n)
    weights = list(mix) if mix is not None else [1.0] * len(non_expert_tiers)
    if len(weights) != len(non_expert_tiers):
        raise InputError(f"--non-expert-mix has {len(weights)} weights but the pool has {len(non_expert_tiers)} "
                         f"non-expert tiers ({', '.join(non_expert_tiers)})")
    wanted = {EXPERT: n_expert, **dict(zip(non_expert_tiers, _largest_remainder(n - n_expert, weights)))}
    short = [f"{tier} needs {k} but has {len(by_tier[tier])}" for tier, k in wanted.items() if k > len(by_tier[tier])]
    if short:
        raise InputError(f"pool too small for N = {n}, α = {alpha}: " + "; ".join(short) + " (collect more episodes)")
    experts = rng.choice(by_tier[EXPERT], n_expert, replace=False).tolist()
    others = [i for tier in non_expert_tiers for i in rng.choice(by_tier[tier], wanted[tier], replace=False).tolist()]
    return experts, others


def label_paths(labels: str | Sequence[str] | None) -> list[str]:
    """The label files a config's ``labels`` names: none, one (a string) or several."""
    if labels is None:
        return []
    return [labels] if isinstance(labels, str) else list(labels)


def _one_or_all(values: list[str]) -> str | tuple[str, ...] | None:
    """One file's value as a string, as the config held it before several files were
    possible, so a one-file annotation keeps its config and fingerprint; none as None."""
    if not values:
        return None
    return values[0] if len(values) == 1 else tuple(values)


def human_labels(paths: Sequence[Path], episode_ids: Collection[int]) -> tuple[list[Label], list[Agreement]]:
    """The labels of one file as they are, or of several files combined, and the annotators' agreement.

    One file is read as it always was (its rows may name several annotators, none of whom
    share a pair, so there is no agreement to measure). Several files are one annotator
    each, combined by :func:`vpil_data.formats.labels.combine_labels`.

    :param paths: the label files.
    :param episode_ids: the pool's episode ids.
    :return: the labels to turn into pairs, and Cohen's κ of every two files (none for one file).
    """
    if len(paths) == 1:
        return read_labels(paths[0], episode_ids), []
    files = read_label_files(paths, episode_ids)
    return combine_labels(files), pairwise_agreement(files)


def label_pairs(labels, rng: np.random.Generator) -> list[Pair]:
    """Pairs from labels: a decided pair's better episode to Γ+, a tie's side drawn from ``rng``."""
    pairs = []
    for label in labels:
        if label.verdict == "tie":
            plus = label.left if rng.random() < 0.5 else label.right
        else:
            plus = label.left if label.verdict == "left" else label.right
        pairs.append(Pair(label.left, label.right, label.verdict, plus, label.annotator or "human"))
    return pairs


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(read_label_bytes(path)).hexdigest()


def run(config: AnnotateConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Annotate the pool; write an ``annotation`` artifact (Γ±, pairs, truth apart)."""
    if config.labels is not None:
        # sorted, so the order of --labels does not make a new artifact (combining is symmetric)
        files = sorted((str(Path(path).resolve()), path) for path in label_paths(config.labels))
        config = replace(config, labels=_one_or_all([resolved for resolved, _ in files]),
                         labels_sha256=_one_or_all([_file_sha256(Path(path)) for _, path in files]))
    config.validate()
    pool = Pool.resolve(store, config.pool)
    episodes = pool.episodes()
    tier_of = {row["id"]: row["tier"] for row in episodes}
    rng = np.random.default_rng(config.seed)
    agreement: list[Agreement] = []
    if config.labels is not None:
        labels, agreement = human_labels([Path(p) for p in label_paths(config.labels)], tier_of)
        pairs = label_pairs(labels, rng)
        plus, minus = [p.plus for p in pairs], [p.minus for p in pairs]
    else:
        experts, others = draw_pool(episodes, config.alpha, config.n_trajectories, config.non_expert_mix, rng)
        if config.mode == "pairwise":
            pairs = simulate_pairs(experts, others, config.flip_rate, rng)
            plus, minus = [p.plus for p in pairs], [p.minus for p in pairs]
        else:
            pairs = []
            split = expected_sample if config.mode == "expected" else expected_split
            plus, minus = split(experts, others, config.alpha, config.flip_rate, rng)
    name = config.name or pool.child_name(Annotation.SUFFIX)
    plain = config_dict(config) | {"pool": pool.ref, "name": name}

    def write(draft: Draft) -> None:
        write_table(draft.path / GAMMA_FILE, "gamma", {
            "episode_id": plus + minus, "side": ["plus"] * len(plus) + ["minus"] * len(minus),
        })
        write_table(draft.path / PAIRS_FILE, "pairs", {
            "pair_id": list(range(len(pairs))), "left": [p.left for p in pairs], "right": [p.right for p in pairs],
            "verdict": [p.verdict for p in pairs], "plus_id": [p.plus for p in pairs],
            "minus_id": [p.minus for p in pairs], "annotator": [p.annotator for p in pairs],
        })
        truth = _truth(plus, minus, pairs, tier_of, config)
        vpil_schemas.validate("annotation-truth", truth)
        (draft.path / TRUTH_FILE).write_text(json.dumps(truth, indent=1, sort_keys=True) + "\n")
        decided = sum(p.verdict != "tie" for p in pairs)
        draft.metrics.update({"gamma_plus": len(plus), "gamma_minus": len(minus), "pairs": len(pairs),
                              "decided_pairs": decided, "tied_pairs": len(pairs) - decided,
                              "source": "human" if config.labels else f"simulated ({config.mode})"})
        if agreement:  # several label files; one file's metrics stay as they were
            draft.metrics["annotator_agreement"] = [a.as_metrics() for a in agreement]
        progress("annotate", 1, 1)

    return find_or_create(store, Annotation, name, plain, [pool], write, force)


def _truth(plus, minus, pairs, tier_of, config: AnnotateConfig) -> dict:
    is_expert = {i: tier_of[i] == EXPERT for i in plus + minus}
    realised = {"gamma_plus": float(np.mean([is_expert[i] for i in plus])),
                "gamma_minus": float(np.mean([is_expert[i] for i in minus]))}
    truth = {
        "episodes": [{"episode_id": i, "tier": tier_of[i], "expert": is_expert[i]} for i in sorted(is_expert)],
        "realised_expert_fraction": realised,
        "realised_alpha": float(np.mean(list(is_expert.values()))),
        "flipped_pairs": [k for k, p in enumerate(pairs) if p.flipped],
    }
    if config.alpha is not None:
        plus_fraction, minus_fraction = expected_fractions(config.alpha, config.flip_rate)
        truth["expected_expert_fraction"] = {"gamma_plus": plus_fraction, "gamma_minus": minus_fraction}
    distinguishable = [p for p in pairs if (tier_of[p.left] == EXPERT) != (tier_of[p.right] == EXPERT)]
    truth["distinguishable_pairs"] = len(distinguishable)
    return truth


def export_pairs(pool: Pool, n_pairs: int = 50, seed: int = 0, alpha: float | None = None) -> list[dict]:
    """Pairs of pool episode ids for a human to label (``{"left", "right"}``, no verdict)."""
    if n_pairs < 1:
        raise InputError(f"--n must be positive, got {n_pairs}")
    if seed < 0:
        raise InputError(f"--seed must be non-negative, got {seed}")
    episodes = pool.episodes()
    rng = np.random.default_rng(seed)
    if alpha is not None:
        AnnotateConfig(pool.ref, alpha, 2 * n_pairs).validate()
        experts, others = draw_pool(episodes, alpha, 2 * n_pairs, None, rng)
        drawn = rng.permutation(np.asarray(experts + others)).tolist()
    else:
        if 2 * n_pairs > len(episodes):
            raise InputError(f"{n_pairs} pairs need {2 * n_pairs} episodes; the pool has {len(episodes)}")
        drawn = rng.choice([r["id"] for r in episodes], 2 * n_pairs, replace=False).tolist()
    return [{"left": a, "right": b} for a, b in zip(drawn[0::2], drawn[1::2])]
