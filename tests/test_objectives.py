"""Value tests of vpil_data.imitation.objectives: the loss's minimiser is each objective's closed-form optimum."""

from __future__ import annotations

import pytest
import torch

from vpil_data.imitation import objectives
from vpil_data.imitation.objectives import EXPERT, GAMMA_MINUS, GAMMA_PLUS, POLICY, Objective, Term

TOLERANCE = 1e-4

# Three distributions on six cells, full support (every optimum is strictly inside (0, 1)).
EXPERT_DENSITY = torch.tensor([0.40, 0.25, 0.15, 0.10, 0.06, 0.04], dtype=torch.float64)
NONEXPERT_DENSITY = torch.tensor([0.05, 0.10, 0.15, 0.20, 0.22, 0.28], dtype=torch.float64)
POLICY_DENSITY = torch.tensor([0.10, 0.30, 0.05, 0.25, 0.20, 0.10], dtype=torch.float64)


def densities(alpha: float, policy: torch.Tensor = POLICY_DENSITY) -> dict[str, torch.Tensor]:
    """Every source's density; Γ± are Theorem 2's mixtures at ``alpha``."""
    plus = (2 * alpha - alpha**2) * EXPERT_DENSITY + (1 - alpha) ** 2 * NONEXPERT_DENSITY
    minus = alpha**2 * EXPERT_DENSITY + (1 - alpha**2) * NONEXPERT_DENSITY
    return {POLICY: policy, GAMMA_PLUS: plus, GAMMA_MINUS: minus, EXPERT: EXPERT_DENSITY}


# The optima as the paper and the notes write them, not derived from the Term lists.
def eq8_optimum(alpha: float, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """σ(z*) of eq. 8: (1+α) p+ / ((1+α) p+ + 2α p_π + (1−α) p−)."""
    plus = (1 + alpha) * p[GAMMA_PLUS]
    return plus / (plus + 2 * alpha * p[POLICY] + (1 - alpha) * p[GAMMA_MINUS])


def reference_optimum(alpha: float, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """σ(z*) of the reference code's loss: (1+α) p+ / ((1+α) p+ + p_π + p−)."""
    plus = (1 + alpha) * p[GAMMA_PLUS]
    return plus / (plus + p[POLICY] + p[GAMMA_MINUS])


def gail_optimum(demonstrations: str, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """σ(z*) of GAIL: p_demo / (p_demo + p_π)."""
    return p[demonstrations] / (p[demonstrations] + p[POLICY])


CASES = {
    "compiler-0.2": (objectives.compiler(0.2), lambda p: eq8_optimum(0.2, p)),
    "compiler-0.7": (objectives.compiler(0.7), lambda p: eq8_optimum(0.7, p)),
    "reference-0.3": (objectives.compiler_reference(0.3), lambda p: reference_optimum(0.3, p)),
    "gail-gamma-plus": (objectives.gail(), lambda p: gail_optimum(GAMMA_PLUS, p)),
    "gail-expert": (objectives.gail(EXPERT), lambda p: gail_optimum(EXPERT, p)),
}


def minimise_loss(objective: Objective, p: dict[str, torch.Tensor]) -> torch.Tensor:
    """σ(z) after minimising ``objectives.loss`` over one free logit per cell, exact expectations."""
    z = torch.zeros(len(p[POLICY]), dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([z], max_iter=1000, tolerance_grad=1e-13, tolerance_change=1e-16,
                                  line_search_fn="strong_wolfe")
    # Every source sees every cell: its logits are z, its per-sample weights its density.
    weights = {source: p[source] for source in objective.sources}

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        value = objectives.loss(objective, {source: z for source in objective.sources}, weights)
        value.backward()
        return value

    optimiser.step(closure)
    return torch.sigmoid(z).detach()


@pytest.mark.parametrize("case", CASES)
def test_loss_minimiser_is_the_closed_form_optimum(case):
    objective, optimum = CASES[case]
    p = densities(0.3)  # the optimum holds for any densities, the objective's α need not match Γ±'s
    expected = optimum(p)
    assert (minimise_loss(objective, p) - expected).abs().max() < TOLERANCE
    assert (torch.sigmoid(objectives.optimal_logits(objective, p)) - expected).abs().max() < 1e-12


@pytest.mark.parametrize("alpha", [0.2, 0.7])
def test_eq8_optimum_is_uninformative_at_the_expert(alpha):
    # Theorem 2: (1+α) p+ = 2α p_E + (1−α) p−, so a policy matching the expert gets σ(z*) = 1/2.
    p = densities(alpha, policy=EXPERT_DENSITY)
    found = minimise_loss(objectives.compiler(alpha), p)
    assert (found - 0.5).abs().max() < TOLERANCE
    assert (objectives.optimal_logits(objectives.compiler(alpha), p).abs()).max() < 1e-12


def with_weights(objective: Objective, weights: dict[str, float]) -> Objective:
    return Objective(objective.name, tuple(Term(t.source, t.label, weights.get(t.source, t.weight))
                                           for t in objective.terms), objective.reward)


def test_a_wrong_weight_would_move_the_optimum_well_past_the_tolerance():
    # The tolerance above is meaningful: every swapped or dropped weight of eq. 8 moves the
    # optimum (at the policy above and at the expert) by over 100 times it.
    alpha = 0.2
    right = objectives.compiler(alpha)
    plus, policy, minus = 1 + alpha, 2 * alpha, 1 - alpha
    wrong = {
        "swap Γ+ and policy": {GAMMA_PLUS: policy, POLICY: plus},
        "swap Γ+ and Γ−": {GAMMA_PLUS: minus, GAMMA_MINUS: plus},
        "swap policy and Γ−": {POLICY: minus, GAMMA_MINUS: policy},
        "drop Γ+'s weight": {GAMMA_PLUS: 1.0},
        "drop the policy's weight": {POLICY: 1.0},
        "drop Γ−'s weight": {GAMMA_MINUS: 1.0},
    }
    for policy_density in (POLICY_DENSITY, EXPERT_DENSITY):
        p = densities(alpha, policy_density)
        expected = torch.sigmoid(objectives.optimal_logits(right, p))
        for name, weights in wrong.items():
            moved = torch.sigmoid(objectives.optimal_logits(with_weights(right, weights), p))
            assert (moved - expected).abs().max() > 100 * TOLERANCE, name


def test_weighted_loss_equals_the_loss_on_repeated_rows():
    objective = objectives.compiler(0.3)
    generator = torch.Generator().manual_seed(0)
    logits = {s: torch.randn(4, generator=generator, dtype=torch.float64) for s in objective.sources}
    counts = {s: torch.randint(1, 5, (4,), generator=generator).to(torch.float64) for s in objective.sources}
    repeated = {s: logits[s].repeat_interleave(counts[s].long()) for s in objective.sources}
    weighted = objectives.loss(objective, logits, counts)
    assert weighted == pytest.approx(float(objectives.loss(objective, repeated)), abs=1e-14)
    # Weights are per-source proportions: scaling one source's weights changes nothing …
    scaled = {**counts, GAMMA_PLUS: 7 * counts[GAMMA_PLUS]}
    assert float(objectives.loss(objective, logits, scaled)) == pytest.approx(float(weighted), abs=1e-14)
    # … uniform weights are the default mean, and unequal ones are not.
    ones = {s: torch.ones(4, dtype=torch.float64) for s in objective.sources}
    assert float(objectives.loss(objective, logits, ones)) == pytest.approx(float(objectives.loss(objective, logits)),
                                                                           abs=1e-14)
    assert abs(float(weighted) - float(objectives.loss(objective, logits))) > 1e-3


def test_optimal_logits_at_one_sided_and_empty_cells():
    # Only demonstrations: +inf; only the policy: −inf; neither: nan (every logit is optimal).
    demonstrations, policy = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0])
    z = objectives.optimal_logits(objectives.gail(), {GAMMA_PLUS: demonstrations, POLICY: policy})
    assert z[0] == float("inf") and z[1] == float("-inf") and torch.isnan(z[2])
