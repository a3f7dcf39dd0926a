"""Exact adversarial imitation on the grid world (vpil_data.imitation.tabular): where each objective leads."""

from __future__ import annotations

import numpy as np
import pytest

from vpil_data.envs.gridworld import GridWorld, vague_mixture_occupancies
from vpil_data.imitation import objectives, tabular
from vpil_data.imitation.objectives import EXPERT, GAMMA_MINUS, GAMMA_PLUS, POLICY

ALPHA = 0.2
ITERATIONS, STEP_SIZE = 400, 0.2  # COMPILER's TV to p_E is 0.013 there, GAIL's to p+ below 1e-3


@pytest.fixture(scope="module")
def slippery():
    """The default 5×5 slippery world, the optimal expert, a uniform non-expert, Γ± at α = 0.2."""
    world = GridWorld()
    p_expert = world.occupancy(world.optimal_policy())
    p_nonexpert = world.occupancy(world.uniform_policy())
    p_plus, p_minus = vague_mixture_occupancies(p_expert, p_nonexpert, ALPHA)
    return world, p_expert, {GAMMA_PLUS: p_plus, GAMMA_MINUS: p_minus, EXPERT: p_expert}


def reached(world, objective, sources):
    return world.occupancy(tabular.imitate(world, objective, sources, ITERATIONS, STEP_SIZE))


def test_compiler_reaches_the_expert_and_gail_on_gamma_plus_does_not(slippery):
    world, p_expert, sources = slippery
    # The non-expert is far enough from the expert that GAIL's answer p+ is clearly off.
    assert tabular.total_variation(sources[GAMMA_PLUS], p_expert) > 0.5
    compiler = reached(world, objectives.compiler(ALPHA), sources)
    assert tabular.total_variation(compiler, p_expert) <= 0.05
    gail = reached(world, objectives.gail(GAMMA_PLUS), sources)
    assert tabular.total_variation(gail, p_expert) >= 0.2
    # GAIL did converge, to its own fixed point: the occupancy of Γ+.
    assert tabular.total_variation(gail, sources[GAMMA_PLUS]) <= 0.01
    # The skyline, GAIL on the expert's own occupancy, reaches the expert too.
    assert tabular.total_variation(reached(world, objectives.gail(EXPERT), sources), p_expert) <= 0.05


def test_compiler_with_a_too_large_alpha_misses_the_expert(slippery):
    # Eq. 8's weights matter: the same loop with α = 0.5 for data made at α = 0.2 stays far off.
    world, p_expert, sources = slippery
    assert tabular.total_variation(reached(world, objectives.compiler(0.5), sources), p_expert) > 0.3


def test_optimal_reward_values(slippery):
    world, p_expert, sources = slippery
    # COMPILER at the expert: σ(z*) = 1/2 on every cell (the uniform non-expert reaches all), −log D = log 2.
    at_expert = tabular.optimal_reward(objectives.compiler(ALPHA), {**sources, POLICY: p_expert})
    assert np.abs(at_expert - np.log(2)).max() < 1e-12
    # GAIL: −log D = −log(p_π / (p+ + p_π)), against the uniform policy's occupancy.
    p_policy = world.occupancy(world.uniform_policy())
    gail = tabular.optimal_reward(objectives.gail(), {**sources, POLICY: p_policy})
    assert np.abs(gail - -np.log(p_policy / (sources[GAMMA_PLUS] + p_policy))).max() < 1e-12


def test_optimal_reward_is_zero_where_no_source_reaches():
    world = GridWorld(size=2, slip=0.0, start=((0, 0),))
    stay = np.eye(world.n_actions)[np.full(world.n_states, 4)]  # never leaves (0, 0)
    p = world.occupancy(stay)
    reward = tabular.optimal_reward(objectives.gail(), {GAMMA_PLUS: p, POLICY: p})
    assert reward[0, 4] == pytest.approx(np.log(2)) and np.count_nonzero(reward) == 1


def test_action_values_solve_the_bellman_equation_for_any_reward(slippery):
    world = slippery[0]
    rng = np.random.default_rng(3)
    policy = rng.dirichlet(np.ones(world.n_actions), size=world.n_states)
    reward = rng.normal(size=(world.n_states, world.n_actions))
    q = world.action_values(policy, reward)
    assert np.abs(q - (reward + world.gamma * world.P @ (policy * q).sum(axis=1))).max() < 1e-12
    # Value identity: μ0 · V = Σ p_π r / (1 − γ), and the default reward is R.
    values = world.policy_values(policy, reward)
    assert world.mu0 @ values == pytest.approx((world.occupancy(policy) * reward).sum() / (1 - world.gamma), rel=1e-10)
    q_star = world.value_iteration()
    assert np.abs(world.action_values(world.optimal_policy()) - q_star).max() < 1e-9


def test_total_variation():
    assert tabular.total_variation([0.5, 0.5, 0.0], [0.0, 0.5, 0.5]) == pytest.approx(0.5)
    assert tabular.total_variation([1.0, 0.0], [0.0, 1.0]) == 1.0
