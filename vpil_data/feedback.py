"""Vague pairwise feedback: the simulated annotator and Theorem 2 (paper, sections 3.2 and 6.1).

One implementation of each, used by the ``annotate`` and ``occupancy`` stages, the grid
world's exact checks and the tests alike.

**The annotator.** A drawn pool holds expert trajectories with ratio α and non-expert
ones; random pairs are formed; a mixed pair sends the expert to Γ+ (the non-expert with
probability ``flip_rate``: annotator error), a pair from the same source is split by a fair
coin (:func:`simulate_pairs`). :func:`expected_sample` is the paper's dataset-generation
formula of section 6.1 instead, and :func:`expected_split` a variant that keeps every
trajectory once.

**Theorem 2.** In the i.i.d.-pairs model Γ+ holds a fraction 2α − α² of experts and Γ− a
fraction α² (:func:`expected_fractions`), so ``p+ = (2α − α²) p_E + (1 − α)² p_NE`` and
``p− = α² p_E + (1 − α²) p_NE`` (:func:`vague_mixture_occupancies`), which
:func:`recover_expert` and :func:`recover_nonexpert` invert.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vpil_data.errors import InputError

# -- Theorem 2 ---------------------------------------------------------------------------------


def expected_fractions(alpha: float, flip_rate: float = 0.0) -> tuple[float, float]:
    """Expected expert fractions of (Γ+, Γ−) in the i.i.d.-pairs model (Theorem 2).

    A pair is expert-expert with probability α² (one expert to each side) and mixed with
    probability 2α(1 − α) (the expert to Γ+ unless flipped).
    """
    both, mixed = alpha**2, 2 * alpha * (1 - alpha)
    return both + mixed * (1 - flip_rate), both + mixed * flip_rate


def check_alpha(alpha: float, low_open: bool, high_open: bool) -> float:
    """``alpha`` as a float inside [0, 1] (each end open or closed), or an :class:`InputError`."""
    alpha = float(alpha)
    ok_low = alpha > 0 if low_open else alpha >= 0
    ok_high = alpha < 1 if high_open else alpha <= 1
    if not (ok_low and ok_high):
        interval = ("(" if low_open else "[") + "0, 1" + (")" if high_open else "]")
        raise InputError(f"alpha must be in {interval}, got {alpha}")
    return alpha


def _check_pair(p_a: np.ndarray, p_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p_a, p_b = np.asarray(p_a, dtype=np.float64), np.asarray(p_b, dtype=np.float64)
    if p_a.shape != p_b.shape:
        raise InputError(f"occupancy shapes differ: {p_a.shape} vs {p_b.shape}")
    return p_a, p_b


def vague_mixture_occupancies(p_expert: np.ndarray, p_nonexpert: np.ndarray,
                              alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Theorem 2, eq. (2): ``(p+, p−)`` of Γ+ and Γ− for expert ratio ``alpha`` in [0, 1]."""
    p_expert, p_nonexpert = _check_pair(p_expert, p_nonexpert)
    alpha = check_alpha(alpha, low_open=False, high_open=False)
    plus_fraction, minus_fraction = expected_fractions(alpha)
    return (plus_fraction * p_expert + (1 - plus_fraction) * p_nonexpert,
            minus_fraction * p_expert + (1 - minus_fraction) * p_nonexpert)


def recover_expert(p_plus: np.ndarray, p_minus: np.ndarray, alpha: float) -> np.ndarray:
    """Theorem 2, eq. (3): ``p_E = (1 + α)/(2α) p+ − (1 − α)/(2α) p−``, ``alpha`` in (0, 1].

    Applied to empirical ``p̂±`` the result sums to 1 but may have negative entries.
    """
    p_plus, p_minus = _check_pair(p_plus, p_minus)
    alpha = check_alpha(alpha, low_open=True, high_open=False)
    return (1 + alpha) / (2 * alpha) * p_plus - (1 - alpha) / (2 * alpha) * p_minus


def recover_nonexpert(p_plus: np.ndarray, p_minus: np.ndarray, alpha: float) -> np.ndarray:
    """Theorem 2, eq. (3): ``p_NE = −α/(2(1 − α)) p+ + (2 − α)/(2 − 2α) p−``, ``alpha`` in [0, 1)."""
    p_plus, p_minus = _check_pair(p_plus, p_minus)
    alpha = check_alpha(alpha, low_open=False, high_open=True)
    return -alpha / (2 * (1 - alpha)) * p_plus + (2 - alpha) / (2 - 2 * alpha) * p_minus


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
    """``½ Σ |p − q|``: 0 for equal distributions, 1 for disjoint ones."""
    return 0.5 * float(np.abs(np.asarray(p, dtype=np.float64) - np.asarray(q, dtype=np.float64)).sum())


# -- the annotator -----------------------------------------------------------------------------


@dataclass
class Pair:
    """One comparison: the two episodes, the verdict, and which went to Γ+."""

    left: int
    right: int
    verdict: str  # what the annotator said: left, right or tie
    plus: int
    annotator: str
    flipped: bool = False  # simulated only; part of the truth

    @property
    def minus(self) -> int:
        return self.right if self.plus == self.left else self.left


def simulate_pairs(experts: list[int], others: list[int], flip_rate: float, rng: np.random.Generator) -> list[Pair]:
    """The paper's vague annotator over random disjoint pairs of the drawn pool (an odd one out is dropped).

    A mixed pair sends its expert to Γ+ unless flipped (probability ``flip_rate``); a pair
    from one source is a tie, split by a fair coin. With i.i.d. labels each pair is two
    independent draws from the mixture: exactly Theorem 2's model.
    """
    expert_set = set(experts)
    order = rng.permutation(np.asarray(experts + others))
    pairs = []
    for left, right in zip(order[0::2].tolist(), order[1::2].tolist()):
        if (left in expert_set) != (right in expert_set):
            better = left if left in expert_set else right
            flipped = bool(rng.random() < flip_rate)
            plus = (right if better == left else left) if flipped else better
            pairs.append(Pair(left, right, "left" if plus == left else "right", plus, "simulated", flipped))
        else:
            plus = left if rng.random() < 0.5 else right
            pairs.append(Pair(left, right, "tie", plus, "simulated"))
    return pairs


def expected_sample(experts: list[int], others: list[int], alpha: float, flip_rate: float,
                    rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """The paper's section 6.1: N trajectories per side, the expected expert counts rounded,
    each side drawn with replacement from D+ (``experts``) and D− (``others``)."""
    n = len(experts) + len(others)
    plus_fraction, minus_fraction = expected_fractions(alpha, flip_rate)

    def side(expert_fraction: float) -> list[int]:
        k = int(round(expert_fraction * n))  # (2α − α²)N for Γ+, α²N for Γ−
        return rng.choice(experts, k, replace=True).tolist() + rng.choice(others, n - k, replace=True).tolist()

    return side(plus_fraction), side(minus_fraction)


def expected_split(experts: list[int], others: list[int], alpha: float, flip_rate: float,
                   rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """Γ+ and Γ− (N/2 each) with the expected expert counts, rounded: each trajectory once."""
    half = (len(experts) + len(others)) // 2
    plus_fraction, _ = expected_fractions(alpha, flip_rate)
    plus_experts = min(len(experts), half, max(0, len(experts) - half, int(round(plus_fraction * half))))
    experts, others = rng.permutation(experts).tolist(), rng.permutation(others).tolist()
    plus = experts[:plus_experts] + others[: half - plus_experts]
    minus = experts[plus_experts:] + others[half - plus_experts:]
    return plus, minus
