"""The tabular check of Theorem 2 on an exactly solvable grid world (vpil_data.envs.gridworld)."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vpil_data.envs.gridworld import (
    GridWorld,
    Trajectory,
    default_horizon,
    empirical_occupancy,
    noisy_policy,
    uniform_policy,
    vague_pairs,
)
from vpil_data.feedback import recover_expert, recover_nonexpert, simulate_pairs, vague_mixture_occupancies
from vpil_data.errors import InputError

ALPHAS = [round(0.1 * k, 1) for k in range(1, 10)]


@pytest.fixture(scope="module")
def world():
    env = GridWorld()
    expert = env.optimal_policy()
    others = [noisy_policy(expert, 0.5), noisy_policy(expert, 0.9)]
    p_expert = env.occupancy(expert)
    p_nonexpert = np.mean([env.occupancy(policy) for policy in others], axis=0)
    return env, expert, others, p_expert, p_nonexpert


def policies_of(env, expert):
    rng = np.random.default_rng(7)
    return {
        "optimal": expert,
        "noisy-0.5": noisy_policy(expert, 0.5),
        "noisy-0.9": noisy_policy(expert, 0.9),
        "uniform": env.uniform_policy(),
        "dirichlet": rng.dirichlet(np.full(env.n_actions, 0.5), size=env.n_states),
    }


def flow_residual(env, p):
    """``Σ_a p(s', a) − (1 − γ) μ0(s') − γ Σ_{s,a} P[s, a, s'] p(s, a)``."""
    return p.sum(axis=1) - (1 - env.gamma) * env.mu0 - env.gamma * np.einsum("sa,sat->t", p, env.P)


def power_series_occupancy(env, policy, steps):
    """Brute force ``Σ_{t<steps} (1 − γ) γ^t μ_t(s) π(a|s)``.

    ``μ_{t+1}(s') = Σ_{s,a} μ_t(s) π(a|s) P[s, a, s']``, no linear solve.
    """
    mu, d = env.mu0.copy(), np.zeros(env.n_states)
    for t in range(steps):
        d += (1 - env.gamma) * env.gamma**t * mu
        mu = np.einsum("s,sa,sat->t", mu, policy, env.P)
    return d[:, None] * policy


def l1(a, b):
    return float(np.abs(a - b).sum())


# -- 1. the MDP and its exact occupancy measures -----------------------------------------------


def test_model_arrays_are_well_formed():
    env = GridWorld()
    assert env.P.shape == (25, 5, 25) and env.R.shape == (25, 5) and env.mu0.shape == (25,)
    assert (env.P >= 0).all() and np.allclose(env.P.sum(axis=2), 1, rtol=0, atol=1e-15)
    assert env.mu0.sum() == pytest.approx(1, abs=1e-15) and set(np.flatnonzero(env.mu0)) == {0, 5, 10, 15, 20}
    assert env.R[env.state(4, 4)].tolist() == [1.0] * 5 and env.R.sum() == 5.0
    # From the centre, "right" lands right with 1 − slip + slip/A, each other neighbour (and stay) slip/A.
    centre = env.state(2, 2)
    assert env.P[centre, 1, env.state(2, 3)] == pytest.approx(0.9 + 0.1 / 5)
    for cell in [(1, 2), (3, 2), (2, 1), (2, 2)]:
        assert env.P[centre, 1, env.state(*cell)] == pytest.approx(0.1 / 5)
    # A move off the grid stays put: "up" in the top-left corner.
    assert env.P[0, 0, 0] == pytest.approx(0.9 + 3 * 0.1 / 5)
    with pytest.raises(ValueError):
        env.P[0, 0, 0] = 0.5
    four = GridWorld(size=3, stay=False, absorbing_goal=True, start=[(0, 0)])
    assert four.n_actions == 4 and four.P[8, :, 8].tolist() == [1.0] * 4 and four.mu0[0] == 1.0
    assert hash(four) == hash(GridWorld(size=3, stay=False, absorbing_goal=True, start=((0, 0),)))
    for bad in [dict(size=0), dict(slip=1.5), dict(gamma=1.0), dict(goal=(5, 0)), dict(start=())]:
        with pytest.raises(InputError):
            GridWorld(**bad)


@pytest.mark.parametrize("name", ["optimal", "noisy-0.5", "noisy-0.9", "uniform", "dirichlet"])
def test_occupancy_is_a_distribution_on_the_bellman_flow(world, name):
    env, expert = world[0], world[1]
    policy = policies_of(env, expert)[name]
    p = env.occupancy(policy)
    assert p.shape == (env.n_states, env.n_actions)
    assert np.abs(flow_residual(env, p)).max() < 1e-12
    # p(s, ·) ∝ π(·|s): the policy is read back from its occupancy (Theorem 1).
    visited = p.sum(axis=1) > 1e-9
    assert np.allclose(p[visited] / p[visited].sum(axis=1, keepdims=True), policy[visited], atol=1e-9)
    # Brute-force power series, γ^2000 ≈ 5e-45.
    assert np.abs(p - power_series_occupancy(env, policy, 2000)).max() < 1e-10
    # The value identity E[Σ γ^t r_t] = Σ p R / (1 − γ).
    assert env.expected_return(policy) == pytest.approx((p * env.R).sum() / (1 - env.gamma), rel=1e-10)


def test_occupancy_values_on_a_deterministic_walk():
    # Slip 0, one start: "right" from (0, 0), then "stay" on (0, 1) forever. By hand,
    # p(0, right) = 1 − γ and p(1, stay) = γ; truncated at 2 steps the weights are 1 : γ over 1 + γ.
    env = GridWorld(size=2, slip=0.0, start=((0, 0),), gamma=0.9)
    right, stay = 1, 4
    policy = np.eye(env.n_actions)[[right, stay, stay, stay]]
    expected = np.zeros((4, 5))
    expected[0, right], expected[1, stay] = 1 - env.gamma, env.gamma
    assert np.abs(env.occupancy(policy) - expected).max() < 1e-15
    expected[0, right], expected[1, stay] = 1 / (1 + env.gamma), env.gamma / (1 + env.gamma)
    assert np.abs(env.occupancy(policy, horizon=2) - expected).max() < 1e-15


@settings(max_examples=20, deadline=None)
@given(size=st.integers(1, 5), slip=st.floats(0, 1), gamma=st.floats(0.3, 0.99), stay=st.booleans(),
       absorbing=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_occupancy_flow_on_random_worlds(size, slip, gamma, stay, absorbing, seed):
    env = GridWorld(size=size, slip=slip, gamma=gamma, stay=stay, absorbing_goal=absorbing,
                    start=[(0, 0), (size - 1, 0)])
    rng = np.random.default_rng(seed)
    policy = rng.dirichlet(np.full(env.n_actions, 0.3), size=env.n_states)
    p = env.occupancy(policy)
    assert np.abs(flow_residual(env, p)).max() < 1e-11
    assert np.abs(p - env.occupancy(policy, horizon=4000)).max() < 1e-10


def test_truncated_occupancy_bias_is_bounded(world):
    env, expert = world[0], world[1]
    horizon = default_horizon(env.gamma)
    assert horizon == 539 and env.gamma**horizon <= 1e-12 < env.gamma ** (horizon - 1)
    for policy in policies_of(env, expert).values():
        p = env.occupancy(policy)
        for h in [1, 10, 60, horizon]:
            p_h = env.occupancy(policy, horizon=h)
            assert l1(p_h, p) <= 2 * env.gamma**h / (1 - env.gamma**h) + 1e-13
        assert l1(env.occupancy(policy, horizon=horizon), p) < 3e-12
        assert np.allclose(env.occupancy(policy, horizon=1), env.mu0[:, None] * policy, rtol=0, atol=1e-15)


def test_optimal_policy_is_greedy_and_beats_the_noisy_ones(world):
    env, expert = world[0], world[1]
    q = env.value_iteration()
    assert np.abs(q - (env.R + env.gamma * env.P @ q.max(axis=1))).max() < 1e-10
    assert set(np.unique(expert)) == {0.0, 1.0} and (expert.sum(axis=1) == 1).all()
    assert np.array_equal(expert, env.optimal_policy())  # ties break the same way every time
    # Policy evaluation of the greedy policy equals the optimal values.
    assert np.abs(env.policy_values(expert) - q.max(axis=1)).max() < 1e-9
    returns = [env.expected_return(noisy_policy(expert, eps)) for eps in [0.0, 0.25, 0.5, 0.9, 1.0]]
    assert returns == sorted(returns, reverse=True) and returns[0] > 1.5 * returns[2] > 0
    assert np.array_equal(noisy_policy(expert, 1.0), uniform_policy(env.n_states, env.n_actions))
    with pytest.raises(InputError):
        noisy_policy(expert, 1.1)
    with pytest.raises(InputError):
        env.occupancy(expert[:, :4])
    with pytest.raises(InputError):
        env.occupancy(expert * 2)


# -- sampling and the empirical estimator ------------------------------------------------------


def test_empirical_occupancy_weights():
    gamma, length = 0.9, 3
    trajectory = Trajectory(np.array([0, 1, 0]), np.array([1, 0, 1]))
    p_hat = empirical_occupancy([trajectory], gamma, n_states=2, n_actions=2)
    norm = 1 - gamma**length
    expected = np.array([[0, (1 - gamma) * (1 + gamma**2)], [(1 - gamma) * gamma, 0]]) / norm
    assert np.allclose(p_hat, expected, rtol=0, atol=1e-15) and p_hat.sum() == pytest.approx(1, abs=1e-15)
    # Trajectories of different lengths each count once (their estimates are averaged).
    short = Trajectory(np.array([1]), np.array([1]))
    both = empirical_occupancy([trajectory, short], gamma, 2, 2)
    assert np.allclose(both, (expected + np.array([[0, 0], [0, 1]])) / 2, rtol=0, atol=1e-15)
    with pytest.raises(InputError):
        empirical_occupancy([], gamma, 2, 2)
    with pytest.raises(InputError):
        empirical_occupancy([Trajectory(np.array([2]), np.array([0]))], gamma, 2, 2)
    with pytest.raises(InputError):  # action 3 of state 0 would alias (1, 1) in a flat index
        empirical_occupancy([Trajectory(np.array([0]), np.array([3]))], gamma, 2, 2)


def test_sampling_is_seeded_and_follows_the_model(world):
    env, expert = world[0], world[1]
    first = env.sample_trajectories(expert, 20, horizon=40, rng=np.random.default_rng(3))
    again = env.sample_trajectories(expert, 20, horizon=40, rng=3)
    assert len(first) == 20 and all(len(t) == 40 for t in first)
    assert all(np.array_equal(a.states, b.states) and np.array_equal(a.actions, b.actions)
               for a, b in zip(first, again))
    assert len(env.sample_trajectories(expert, 3, rng=0)[0]) == default_horizon(env.gamma)
    for trajectory in first:
        assert env.mu0[trajectory.states[0]] > 0
        assert (expert[trajectory.states, trajectory.actions] == 1).all()  # deterministic expert
        assert (env.P[trajectory.states[:-1], trajectory.actions[:-1], trajectory.states[1:]] > 0).all()
    with pytest.raises(InputError):
        env.sample_trajectories(expert, 2)  # no rng: sampling must be seeded


def test_empirical_occupancy_is_unbiased_for_the_truncated_measure(world):
    # With a short horizon the estimator targets p_H, not p: 4000 trajectories of 8 steps.
    env, expert = world[0], world[1]
    policy = noisy_policy(expert, 0.5)
    p_hat = env.empirical_occupancy(env.sample_trajectories(policy, 4000, horizon=8, rng=11))
    assert p_hat.sum() == pytest.approx(1, abs=1e-12)
    distance_to_truncated = l1(p_hat, env.occupancy(policy, horizon=8))
    assert distance_to_truncated < 0.06 < l1(env.occupancy(policy, horizon=8), env.occupancy(policy))


# -- 2. Theorem 2 on exact occupancies ---------------------------------------------------------


def population_occupancies(p_expert, p_nonexpert, alpha):
    """``(p+, p−)`` by enumerating the vague process: ordered pair sources and the tie coin."""
    occupancy = {"E": p_expert, "N": p_nonexpert}
    chance = {"E": alpha, "N": 1 - alpha}
    p_plus, p_minus = np.zeros_like(p_expert), np.zeros_like(p_expert)
    for first, second in itertools.product("EN", repeat=2):
        pair = chance[first] * chance[second]
        if first != second:  # the expert goes to Γ+
            outcomes = [(1.0, "E", "N")]
        else:  # same source: a fair coin picks which one goes to Γ+
            outcomes = [(0.5, first, second), (0.5, second, first)]
        for coin, to_plus, to_minus in outcomes:
            p_plus += pair * coin * occupancy[to_plus]
            p_minus += pair * coin * occupancy[to_minus]
    return p_plus, p_minus


@pytest.mark.parametrize("alpha", ALPHAS)
def test_theorem_2_identities_are_exact(world, alpha):
    env, _, _, p_expert, p_nonexpert = world
    p_plus, p_minus = vague_mixture_occupancies(p_expert, p_nonexpert, alpha)
    assert np.abs(p_plus - ((2 * alpha - alpha**2) * p_expert + (1 - alpha) ** 2 * p_nonexpert)).max() < 1e-15
    assert np.abs(p_minus - (alpha**2 * p_expert + (1 - alpha**2) * p_nonexpert)).max() < 1e-15
    for p in (p_plus, p_minus):
        assert np.abs(flow_residual(env, p)).max() < 1e-12  # a mixture of occupancies is on the flow
    assert np.abs(recover_expert(p_plus, p_minus, alpha) - p_expert).max() < 1e-12
    assert np.abs(recover_nonexpert(p_plus, p_minus, alpha) - p_nonexpert).max() < 1e-12
    # The population of Γ± from the pair outcomes α², (1 − α)², 2α(1 − α).
    population_plus, population_minus = population_occupancies(p_expert, p_nonexpert, alpha)
    assert np.abs(population_plus - p_plus).max() < 1e-15
    assert np.abs(population_minus - p_minus).max() < 1e-15
    # Γ+ is "not worse" than Γ−: J+ − J− = 2α(1 − α) (J_E − J_NE) > 0.
    value = lambda p: float((p * env.R).sum())  # noqa: E731
    gap = value(p_plus) - value(p_minus)
    assert gap == pytest.approx(2 * alpha * (1 - alpha) * (value(p_expert) - value(p_nonexpert)), abs=1e-14)
    assert gap > 0


def test_theorem_2_edge_cases(world):
    p_expert, p_nonexpert = world[3], world[4]
    p_plus, p_minus = vague_mixture_occupancies(p_expert, p_nonexpert, 1.0)
    assert np.array_equal(p_plus, p_expert) and np.array_equal(p_minus, p_expert)
    assert np.array_equal(recover_expert(p_plus, p_minus, 1.0), p_expert)
    p_plus, p_minus = vague_mixture_occupancies(p_expert, p_nonexpert, 0.0)
    assert np.array_equal(p_plus, p_nonexpert) and np.array_equal(p_minus, p_nonexpert)
    for bad in [lambda: recover_expert(p_plus, p_minus, 0.0), lambda: recover_nonexpert(p_plus, p_minus, 1.0),
                lambda: vague_mixture_occupancies(p_expert, p_nonexpert, 1.2),
                lambda: recover_expert(p_plus, p_minus[:3], 0.5)]:
        with pytest.raises(InputError):
            bad()


def vague_split(is_expert: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """Index arrays (Γ+, Γ−) into a labelled pool, split by the pipeline's annotator."""
    pairs = simulate_pairs(np.flatnonzero(is_expert).tolist(), np.flatnonzero(~is_expert).tolist(), 0.0, rng)
    return np.array([p.plus for p in pairs]), np.array([p.minus for p in pairs])


def test_the_annotator_puts_the_theorem_2_expert_fractions_in_gamma_plus():
    rng = np.random.default_rng(5)
    alpha, n = 0.3, 200_000
    is_expert = rng.random(n) < alpha
    plus, minus = vague_split(is_expert, rng)
    assert len(plus) == len(minus) == n // 2 and len(np.intersect1d(plus, minus)) == 0
    # Binomial fractions over 100 000 pairs: standard deviation ≤ 0.0016, so 0.006 is ≥ 3.7 σ.
    assert is_expert[plus].mean() == pytest.approx(2 * alpha - alpha**2, abs=0.006)
    assert is_expert[minus].mean() == pytest.approx(alpha**2, abs=0.006)
    # Every mixed pair sent its expert up: Γ− never holds an expert whose partner was not one.
    assert not (is_expert[minus] & ~is_expert[plus]).any()
    # An exact-ratio pool (3 experts in 10) under disjoint pairing: α (2 − α − 1/n) / (1 − 1/n) = 0.5333…
    fixed = np.zeros(10, dtype=bool)
    fixed[:3] = True
    share = np.mean([fixed[vague_split(fixed, rng)[0]].mean() for _ in range(4000)])
    assert share == pytest.approx(0.3 * (2 - 0.3 - 0.1) / 0.9, abs=0.01)
    assert abs(share - (2 * 0.3 - 0.09)) > 0.015


def test_sample_pool(world):
    env, expert, others = world[0], world[1], world[2]
    pool, is_expert = env.sample_pool(expert, others, 0.3, 40, horizon=12, rng=2, exact_ratio=True)
    assert len(pool) == 40 and is_expert.sum() == 12 and all(len(t) == 12 for t in pool)
    for trajectory, expert_one in zip(pool, is_expert):
        if expert_one:  # the deterministic expert's actions
            assert (expert[trajectory.states, trajectory.actions] == 1).all()
    again, labels = env.sample_pool(expert, others, 0.3, 40, horizon=12, rng=2, exact_ratio=True)
    assert np.array_equal(labels, is_expert) and all(np.array_equal(a.states, b.states) for a, b in zip(pool, again))
    plus, minus = vague_pairs(pool, is_expert, rng=np.random.default_rng(1))
    assert len(plus) == len(minus) == 20
    with pytest.raises(InputError):
        env.sample_pool(expert, [], 0.5, 10, rng=0)
    with pytest.raises(InputError):
        vague_pairs(pool, is_expert[:5], rng=0)


# -- 3. empirical Γ± converge to the exact mixtures --------------------------------------------

POOL_SIZES = (50, 200, 800, 3200)
REPLICATES = 3
CONVERGENCE_ALPHA = 0.3


@pytest.fixture(scope="module")
def convergence(world):
    """Mean L1 distances over ``REPLICATES`` independent pools per size, seeded."""
    env, expert, others, p_expert, p_nonexpert = world
    p_plus, p_minus = vague_mixture_occupancies(p_expert, p_nonexpert, CONVERGENCE_ALPHA)
    rng = np.random.default_rng(20240611)
    distances = {}
    for n in POOL_SIZES:
        rows = []
        for _ in range(REPLICATES):
            pool, is_expert = env.sample_pool(expert, others, CONVERGENCE_ALPHA, n, rng=rng)
            gamma_plus, gamma_minus = vague_pairs(pool, is_expert, rng)
            plus_hat, minus_hat = env.empirical_occupancy(gamma_plus), env.empirical_occupancy(gamma_minus)
            expert_hat = recover_expert(plus_hat, minus_hat, CONVERGENCE_ALPHA)
            rows.append((l1(plus_hat, p_plus), l1(minus_hat, p_minus), l1(expert_hat, p_expert),
                         l1(plus_hat, p_expert)))
        distances[n] = np.mean(rows, axis=0)
    print("\nmean L1 over", REPLICATES, "pools (Γ+, Γ−, recovered p_E, naive Γ+ vs p_E):")
    for n, row in distances.items():
        print(f"  N={n:5d}: " + "  ".join(f"{x:.4f}" for x in row))
    return distances


def test_empirical_gamma_plus_minus_and_recovery_converge(convergence):
    table = np.array([convergence[n] for n in POOL_SIZES])  # rows: pool size; cols: Γ+, Γ−, recovered, naive
    # Each of Γ+, Γ− and the recovered p_E gets closer as the pool grows …
    assert (np.diff(table[:, :3], axis=0) < 0).all()
    # … and is small at N = 3200 (1600 trajectories per side). Calibrated over 30 other seeds
    # (means of 3 pools): at most 0.046 for Γ±, at most 0.110 for the recovery (its error is
    # amplified by the coefficients (1 + α)/(2α) ≈ 2.2 and (1 − α)/(2α) ≈ 1.2).
    plus, minus, recovered, naive = table[-1]
    assert plus < 0.06 and minus < 0.06 and recovered < 0.14
    # The naive target (Γ+ taken as expert data) stays biased by (1 − α)² ‖p_E − p_NE‖₁ ≈ 0.62.
    assert naive > 0.5 > 4 * recovered
    # Rate: 64 times the data should shrink the error about sqrt(64) = 8 times (slack 2× each way;
    # over 30 other seeds the ratio ranged 5.4–10.4).
    ratios = table[0, :3] / table[-1, :3]
    assert ((ratios > 4) & (ratios < 16)).all(), ratios
    # Neighbouring sizes (4× the data): about 2× smaller (30 other seeds: 1.33–2.86).
    steps = table[:-1, :3] / table[1:, :3]
    assert ((steps > 1.15) & (steps < 4)).all(), steps


def test_truncation_bias_is_negligible_against_sampling_error(world, convergence):
    env = world[0]
    horizon = default_horizon(env.gamma)
    assert 2 * env.gamma**horizon / (1 - env.gamma**horizon) < 1e-9 * convergence[POOL_SIZES[-1]][0]
    assert math.isclose(sum((1 - env.gamma) * env.gamma**t for t in range(horizon)) / (1 - env.gamma**horizon), 1.0)
