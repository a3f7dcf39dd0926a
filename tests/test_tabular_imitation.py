"""Exact adversarial imitation on the grid world (vpil_data.imitation.tabular): where each objective leads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vpil_data.envs.gridworld import GridWorld, Trajectory
from vpil_data.feedback import vague_mixture_occupancies
from vpil_data.imitation import objectives, tabular
from vpil_data.imitation.objectives import EXPERT, GAMMA_MINUS, GAMMA_PLUS, POLICY
from vpil_data.imitation.sampling import SourceSampler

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


def test_stop_at_goal_cuts_after_the_first_goal_step():
    world = GridWorld(size=2)  # goal: state 3
    passes = Trajectory(np.array([0, 1, 3, 1, 3]), np.array([1, 2, 0, 2, 4]))
    never = Trajectory(np.array([0, 0, 2]), np.array([4, 2, 4]))
    cut, same = world.stop_at_goal([passes, never])
    assert cut.states.tolist() == [0, 1, 3] and cut.actions.tolist() == [1, 2, 0]
    assert same.states.tolist() == [0, 0, 2] and same.actions.tolist() == [4, 2, 4]


def test_total_variation():
    assert tabular.total_variation([0.5, 0.5, 0.0], [0.0, 0.5, 0.5]) == pytest.approx(0.5)
    assert tabular.total_variation([1.0, 0.0], [0.0, 1.0]) == 1.0


# -- Theorem 2 counts trajectories: the discriminator's sampling unit (imitation.sampling) -------

TRAJECTORIES = 100  # Γ± of exact composition at α = 0.2: 36 + 64 and 4 + 96 trajectories


@pytest.fixture(scope="module")
def unequal_lengths():
    """A deterministic world where the expert's episodes last 9 steps and the non-expert's 30.

    Slip 0 and one start cell: every expert trajectory is the same (right ×4, down ×4, the
    goal), and so is every non-expert one (right ×4, then it stays in the top-right corner,
    never reaching the goal). Rows are (state, action) cells; each source is a list of them
    with its trajectory ids.
    """
    world = GridWorld(slip=0.0, start=((0, 0),))
    wrong_corner = GridWorld(slip=0.0, start=((0, 0),), goal=(0, 4)).optimal_policy()
    expert = world.stop_at_goal(world.sample_trajectories(world.optimal_policy(), 1, horizon=30, rng=0))[0]
    nonexpert = world.stop_at_goal(world.sample_trajectories(wrong_corner, 1, horizon=30, rng=0))[0]
    assert (len(expert), len(nonexpert)) == (9, 30)

    def source(n_expert: int, n_nonexpert: int) -> tuple[np.ndarray, np.ndarray]:
        episodes = [expert] * n_expert + [nonexpert] * n_nonexpert
        cells = np.concatenate([t.states * world.n_actions + t.actions for t in episodes])
        ids = np.repeat(np.arange(len(episodes)), [len(t) for t in episodes])
        return cells, ids

    n, alpha = TRAJECTORIES, ALPHA
    counts = {GAMMA_PLUS: ((2 * alpha - alpha**2) * n, (1 - alpha) ** 2 * n),
              GAMMA_MINUS: (alpha**2 * n, (1 - alpha**2) * n),
              POLICY: (n, 0)}  # the policy is the expert: its samples are the expert's trajectories
    sources = {name: source(round(e), round(ne)) for name, (e, ne) in counts.items()}
    assert [len(np.unique(sources[s][1])) for s in (GAMMA_PLUS, GAMMA_MINUS)] == [n, n]
    return world, expert, nonexpert, sources


def cell_densities(world, sources, sampling):
    """Each source's distribution over (s, a) cells when its rows are drawn by ``SourceSampler``."""
    return {name: np.bincount(cells, weights=SourceSampler(ids, sampling).probabilities(),
                              minlength=world.n_states * world.n_actions)
            for name, (cells, ids) in sources.items()}


def demonstration_probability(densities):
    """σ(z*) of eq. 8 at the true α on every cell some source visits."""
    visited = np.logical_or.reduce([p > 0 for p in densities.values()])
    z = objectives.optimal_logits(objectives.compiler(ALPHA),
                                  {name: torch.as_tensor(p) for name, p in densities.items()})
    return torch.sigmoid(z).numpy()[visited]


def test_per_episode_sampling_makes_the_expert_eq8_fixed_point(unequal_lengths):
    world, expert, nonexpert, sources = unequal_lengths
    densities = cell_densities(world, sources, "episode")
    # Per episode, Γ± are Theorem 2's mixtures of the two trajectories' own row distributions …
    own = {name: np.bincount(t.states * world.n_actions + t.actions, minlength=world.n_states * world.n_actions)
           / len(t) for name, t in (("expert", expert), ("nonexpert", nonexpert))}
    p_plus, p_minus = vague_mixture_occupancies(own["expert"], own["nonexpert"], ALPHA)
    assert np.abs(densities[GAMMA_PLUS] - p_plus).max() < 1e-12
    assert np.abs(densities[GAMMA_MINUS] - p_minus).max() < 1e-12
    # … so the eq. 8 discriminator against the expert's samples is uninformative on every visited cell.
    assert np.abs(demonstration_probability(densities) - 0.5).max() < 1e-12


def test_per_transition_sampling_moves_the_eq8_fixed_point_off_the_expert(unequal_lengths):
    world, _, _, sources = unequal_lengths
    # Per transition the short expert episodes count less: Γ+ is 324 / 2244 = 14% expert rows, not 36%.
    off = np.abs(demonstration_probability(cell_densities(world, sources, "transition")) - 0.5)
    assert off.max() > 0.1


@pytest.mark.parametrize("sampling, expert_share", [("episode", 0.36), ("transition", 36 * 9 / (36 * 9 + 64 * 30))])
def test_sampler_draws_with_its_probabilities(unequal_lengths, sampling, expert_share):
    world, _, _, sources = unequal_lengths
    cells, ids = sources[GAMMA_PLUS]
    sampler = SourceSampler(ids, sampling)
    probabilities = sampler.probabilities()
    expert_rows = ids < 36  # Γ+ lists its 36 expert trajectories first
    assert probabilities.sum() == pytest.approx(1, abs=1e-12)
    assert probabilities[expert_rows].sum() == pytest.approx(expert_share, abs=1e-12)
    draws = sampler.sample(400_000, torch.Generator().manual_seed(0)).numpy()
    # Binomial shares over 400 000 draws: standard deviation ≤ 8e-4, so 4e-3 is 5 σ.
    assert expert_rows[draws].mean() == pytest.approx(expert_share, abs=4e-3)
    n_cells = world.n_states * world.n_actions
    drawn = np.bincount(cells[draws], minlength=n_cells) / len(draws)
    assert np.abs(drawn - np.bincount(cells, weights=probabilities, minlength=n_cells)).max() < 4e-3
