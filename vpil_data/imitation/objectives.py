"""Discriminator objectives: which samples the discriminator sees, with which label and weight.

Convention: the discriminator outputs a logit z with σ(z) the probability that a sample
comes from the *demonstration side* (Γ+, or the expert's data). The paper's D is the
other side's probability, D = 1 − σ(z), so its policy reward −log D is softplus(z).

- COMPILER (paper, eq. 8): max_D 2α E_π log D + (1−α) E_Γ− log D + (1+α) E_Γ+ log(1−D).
  Its optimum matches p_π to p_E = (1+α)/(2α) p+ − (1−α)/(2α) p− (Theorem 2), since
  (1+α) p+ = 2α p_E + (1−α) p−.
- ``reference``: what the authors' code optimises (TF's ``pos_weight`` weights only the
  label-1 term): weights 1 (policy), 1+α (Γ+), 1 (Γ−) and reward σ(z); its fixed point is
  p_π = 2p+ − p−, not the expert. (The authors' TensorFlow code, github caixq1996/COMPILER,
  adversary_COMPILER.py, passes the paper's weights as ``pos_weight`` of
  ``weighted_cross_entropy_with_logits``, which scales label-1 terms only: the policy's 2α
  and Γ−'s 1 − α, both label 0, have no effect.)
- GAIL (Ho & Ermon 2016): policy against the demonstrations, equal weights.
- AIRL (Fu, Luo & Levine 2018): GAIL's terms, with a discriminator of AIRL's form
  (:mod:`vpil_data.imitation.airl`).

A new objective is a new list of :class:`Term`; the adversarial loop never changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from vpil_data.errors import InputError

POLICY, GAMMA_PLUS, GAMMA_MINUS, EXPERT = "policy", "gamma_plus", "gamma_minus", "expert"
AIRL, CAIL = "airl", "cail"  # the objectives whose discriminator has AIRL's form
DEMONSTRATIONS = "demonstrations"  # Γ+ and Γ− together: CAIL weighs them itself


@dataclass(frozen=True)
class Term:
    """E_source[label·log σ(z) + (1 − label)·log(1 − σ(z))], scaled by ``weight``."""

    source: str
    label: float
    weight: float


@dataclass(frozen=True)
class Objective:
    name: str
    terms: tuple[Term, ...]
    reward: str  # default policy reward, a key of REWARDS
    # default discriminator sampling (vpil_data.imitation.sampling): "episode" counts trajectories
    # as Theorem 2 does; "transition" is GAIL's and the reference code's pooled transitions
    sampling: str = "transition"

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(t.source for t in self.terms)


def compiler(alpha: float) -> Objective:
    """Eq. 8 with the paper's weights; reward −log D."""
    _check_alpha(alpha)
    return Objective("compiler", (Term(GAMMA_PLUS, 1.0, 1 + alpha), Term(POLICY, 0.0, 2 * alpha),
                                  Term(GAMMA_MINUS, 0.0, 1 - alpha)), "neg-log-d", "episode")


def compiler_reference(alpha: float) -> Objective:
    """The reference code's coded loss: weights 1+α (Γ+), 1 (policy), 1 (Γ−); reward σ(z)."""
    _check_alpha(alpha)
    return Objective("compiler-reference", (Term(GAMMA_PLUS, 1.0, 1 + alpha), Term(POLICY, 0.0, 1.0),
                                            Term(GAMMA_MINUS, 0.0, 1.0)), "sigmoid")


def gail(demonstrations: str = GAMMA_PLUS) -> Objective:
    """Plain GAIL: ``demonstrations`` (Γ+, or the expert's own episodes) against the policy."""
    return Objective("gail", (Term(demonstrations, 1.0, 1.0), Term(POLICY, 0.0, 1.0)), "neg-log-d")


def airl() -> Objective:
    """AIRL (Fu, Luo & Levine 2018): Γ+ against the policy, with the disentangled discriminator
    of :mod:`vpil_data.imitation.airl` (logit f − log π); reward f − log π."""
    return Objective(AIRL, (Term(GAMMA_PLUS, 1.0, 1.0), Term(POLICY, 0.0, 1.0)), "logit")


def cail() -> Objective:
    """CAIL (Zhang et al. 2021): every demonstration (Γ+ and Γ−) against the policy, each
    weighted by its learned confidence (:mod:`vpil_data.imitation.cail`); AIRL's form and reward."""
    return Objective(CAIL, (Term(DEMONSTRATIONS, 1.0, 1.0), Term(POLICY, 0.0, 1.0)), "logit")


def _check_alpha(alpha: float) -> None:
    if not 0 < alpha <= 1:
        raise InputError(f"COMPILER needs an expert ratio α in (0, 1], got {alpha}")


# Policy rewards from the logit z (higher: more demonstration-like).
REWARDS = {
    "neg-log-d": lambda z: F.softplus(z),  # −log D = −log(1 − σ(z)), the paper's and GAIL's
    "logit": lambda z: z,  # log σ(z) − log(1 − σ(z)) (AIRL-style: both signs)
    "sigmoid": torch.sigmoid,  # the reference code's σ(z), bounded and always positive
}


def loss(objective: Objective, logits: dict[str, torch.Tensor],
         weights: dict[str, torch.Tensor] | None = None, term_weights: torch.Tensor | None = None) -> torch.Tensor:
    """The negated objective, normalised by the total weight (so learning rates transfer).

    ``logits[source]`` holds the discriminator's logits on that source's samples. Each term's
    expectation is their mean, or, with ``weights``, the ``weights[source]``-weighted mean
    (per-sample probabilities, scaled freely: each source's weights are normalised to sum to
    1), which makes the loss an exact expectation over a discrete density.

    Logits of shape (K, n) (K stacked discriminators) give K losses, one per member;
    ``term_weights`` (K, n_terms) then gives each member its own term weights (COMPILER-E
    seeds whose α̂ differ), in place of the objective's.
    """
    if term_weights is None:
        term_weights = torch.tensor([t.weight for t in objective.terms])
    value = sum(term_weights[..., i] * _expected_cross_entropy(logits[t.source], t.label,
                                                               None if weights is None else weights[t.source])
                for i, t in enumerate(objective.terms) if bool((term_weights[..., i] > 0).any()))
    return value / term_weights.sum(-1)


def _expected_cross_entropy(logits: torch.Tensor, label: float, weights: torch.Tensor | None) -> torch.Tensor:
    # reduced over the last dim only: (K, n) logits of K stacked discriminators give K losses
    terms = F.binary_cross_entropy_with_logits(logits, torch.full_like(logits, label), reduction="none")
    if weights is None:
        return terms.mean(-1)
    return (terms * weights).sum(-1) / weights.sum(-1)


def optimal_logits(objective: Objective, densities: dict[str, torch.Tensor]) -> torch.Tensor:
    """The logit that maximises ``objective`` separately on each cell of a discrete space.

    ``densities[source]`` is the source's probability of each cell (one shared shape). On a
    cell the objective is ``Σ_t w_t p_t(x) [ℓ_t log σ(z) + (1 − ℓ_t) log(1 − σ(z))]``, which is
    maximised by ``σ(z*) = Σ_t w_t ℓ_t p_t(x) / Σ_t w_t p_t(x)``; for COMPILER (eq. 8)
    ``σ(z*) = (1+α) p+ / ((1+α) p+ + 2α p_π + (1−α) p−)``, which is 1/2 exactly where
    ``p_π = p_E`` (Theorem 2). Returned as ``z* = log Σ w ℓ p − log Σ w (1 − ℓ) p``: ±inf
    where only one side has mass, nan where no source has any (every logit is optimal).
    """
    positive = sum(t.weight * t.label * densities[t.source] for t in objective.terms)
    negative = sum(t.weight * (1 - t.label) * densities[t.source] for t in objective.terms)
    return torch.log(positive) - torch.log(negative)
