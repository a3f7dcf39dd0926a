"""Discriminator objectives: which samples the discriminator sees, with which label and weight.

Convention: the discriminator outputs a logit z with σ(z) the probability that a sample
comes from the *demonstration side* (Γ+, or the expert's data). The paper's D is the
other side's probability, D = 1 − σ(z), so its policy reward −log D is softplus(z).

- COMPILER (paper, eq. 8): max_D 2α E_π log D + (1−α) E_Γ− log D + (1+α) E_Γ+ log(1−D).
  Its optimum matches p_π to p_E = (1+α)/(2α) p+ − (1−α)/(2α) p− (Theorem 2), since
  (1+α) p+ = 2α p_E + (1−α) p−.
- ``reference``: what the authors' code optimises (TF's ``pos_weight`` weights only the
  label-1 term): weights 1 (policy), 1+α (Γ+), 1 (Γ−) and reward σ(z); its fixed point is
  p_π = 2p+ − p−, not the expert (notes/reference-implementation.md).
- GAIL (Ho & Ermon 2016): policy against the demonstrations, equal weights.

A new objective is a new list of :class:`Term`; the adversarial loop never changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from vpil_data.errors import InputError

POLICY, GAMMA_PLUS, GAMMA_MINUS, EXPERT = "policy", "gamma_plus", "gamma_minus", "expert"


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

    @property
    def sources(self) -> tuple[str, ...]:
        return tuple(t.source for t in self.terms)


def compiler(alpha: float) -> Objective:
    """Eq. 8 with the paper's weights; reward −log D."""
    _check_alpha(alpha)
    return Objective("compiler", (Term(GAMMA_PLUS, 1.0, 1 + alpha), Term(POLICY, 0.0, 2 * alpha),
                                  Term(GAMMA_MINUS, 0.0, 1 - alpha)), "neg-log-d")


def compiler_reference(alpha: float) -> Objective:
    """The reference code's coded loss: weights 1+α (Γ+), 1 (policy), 1 (Γ−); reward σ(z)."""
    _check_alpha(alpha)
    return Objective("compiler-reference", (Term(GAMMA_PLUS, 1.0, 1 + alpha), Term(POLICY, 0.0, 1.0),
                                            Term(GAMMA_MINUS, 0.0, 1.0)), "sigmoid")


def gail(demonstrations: str = GAMMA_PLUS) -> Objective:
    """Plain GAIL: ``demonstrations`` (Γ+, or the expert's own episodes) against the policy."""
    return Objective("gail", (Term(demonstrations, 1.0, 1.0), Term(POLICY, 0.0, 1.0)), "neg-log-d")


def _check_alpha(alpha: float) -> None:
    if not 0 < alpha <= 1:
        raise InputError(f"COMPILER needs an expert ratio α in (0, 1], got {alpha}")


# Policy rewards from the logit z (higher: more demonstration-like).
REWARDS = {
    "neg-log-d": lambda z: F.softplus(z),  # −log D = −log(1 − σ(z)), the paper's and GAIL's
    "logit": lambda z: z,  # log σ(z) − log(1 − σ(z)) (AIRL-style: both signs)
    "sigmoid": torch.sigmoid,  # the reference code's σ(z), bounded and always positive
}


def loss(objective: Objective, logits: dict[str, torch.Tensor]) -> torch.Tensor:
    """The negated objective, normalised by the total weight (so learning rates transfer)."""
    total = sum(t.weight for t in objective.terms)
    value = sum(t.weight * F.binary_cross_entropy_with_logits(logits[t.source], torch.full_like(logits[t.source], t.label))
                for t in objective.terms if t.weight > 0)
    return value / total
