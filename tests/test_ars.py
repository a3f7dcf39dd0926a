"""ARS (the demonstrators' learner for the paper's four envs) and its linear policy."""

import numpy as np
import pytest
import torch

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.rl import ars
from vpil_data.rl.policy import ActorCritic, LinearPolicy, load_policy
from vpil_data.rl.rollout import evaluate

PENDULUM = EnvSpec("InvertedPendulum-v5")


def test_update_moves_along_the_top_directions_scaled_by_their_spread():
    config = ars.ARSConfig(n_directions=3, top_directions=2, step_size=0.5)
    directions = np.array([[[1.0, 0.0]], [[0.0, 1.0]], [[1.0, 1.0]]])
    plus, minus = np.array([3.0, 0.0, 10.0]), np.array([1.0, 2.0, 10.0])
    # top 2 by max(r+, r-): direction 2 (10) then direction 0 (3); direction 1 (2) is dropped
    spread = np.std([10.0, 3.0, 10.0, 1.0])
    expected = 0.5 / (2 * spread) * ((10 - 10) * directions[2] + (3 - 1) * directions[0])
    np.testing.assert_allclose(ars.update(np.zeros((1, 2)), directions, plus, minus, config), expected)


def test_update_of_equal_returns_is_no_step_and_no_division_by_zero():
    config = ars.ARSConfig(n_directions=2, top_directions=2)
    moved = ars.update(np.ones((1, 2)), np.ones((2, 1, 2)), np.full(2, 5.0), np.full(2, 5.0), config)
    np.testing.assert_array_equal(moved, np.ones((1, 2)))


def test_ars_learns_the_pendulum_and_is_reproducible():
    config = ars.ARSConfig(step_size=0.1, noise=0.1, n_workers=1)
    first = ars.train(PENDULUM, config, 20000, seed=3)
    again = ars.train(PENDULUM, config, 20000, seed=3)
    np.testing.assert_array_equal(first.policy.weight, again.policy.weight)
    assert first.env_steps >= 20000 and first.episodes[-1][0] == first.env_steps
    returns, _ = evaluate(first.policy, PENDULUM, [11, 12, 13], deterministic=True, n_workers=1)
    untrained = LinearPolicy(4, 1, np.array([-3.0]), np.array([3.0]), 0.1)
    baseline, _ = evaluate(untrained, PENDULUM, [11, 12, 13], deterministic=True, n_workers=1)
    assert returns.min() == 1000 and baseline.max() < 100


def test_reward_shift_changes_what_is_learned_not_what_is_reported():
    shifted = ars.train(PENDULUM, ars.ARSConfig(n_directions=2, top_directions=1, reward_shift=1.0, n_workers=1), 500, 0)
    plain = ars.train(PENDULUM, ars.ARSConfig(n_directions=2, top_directions=1, n_workers=1), 500, 0)
    # the pendulum pays 1 a step but the terminal one: the reported return is the unshifted one
    assert all(r in (t, t - 1) for _, r, t in shifted.episodes)
    # shifted, every episode scores 0 or -1 by the same rule: every direction ties and the policy never moves
    assert not shifted.policy.weight.any() and plain.policy.weight.any()


def test_linear_policy_round_trips_and_loads_through_the_one_loader(tmp_path):
    policy = LinearPolicy(3, 2, np.array([-1.0, -2.0]), np.array([1.0, 2.0]), 0.2)
    policy.weight = np.arange(6.0).reshape(2, 3)
    policy.obs_mean, policy.obs_std = np.array([1.0, 0.0, -1.0]), np.array([2.0, 1.0, 0.5])
    path = tmp_path / "linear.pt"
    torch.save(policy.checkpoint(), path)
    loaded = load_policy(path)
    obs = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(loaded.act(obs, deterministic=True), policy.act(obs, deterministic=True))
    np.testing.assert_allclose(policy.act(obs, deterministic=True), ((obs - [1, 0, -1]) / [2, 1, 0.5]) @ policy.weight.T)
    sampled = loaded.act(np.zeros((20000, 3)) + [1, 0, -1], generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(sampled.std(0), [0.2, 0.4], rtol=0.05)  # noise scales with the half-width
    with pytest.raises(InputError, match="not a Gaussian actor-critic"):
        ActorCritic.load(path)


def test_a_linear_policy_file_with_wrong_shapes_is_refused(tmp_path):
    data = LinearPolicy(3, 2, -np.ones(2), np.ones(2), 0.1).checkpoint()
    data["weight"] = torch.zeros(3, 3)
    torch.save(data, tmp_path / "bad.pt")
    with pytest.raises(InputError, match="not a readable vpil policy file"):
        load_policy(tmp_path / "bad.pt")


def test_presets_are_the_ars_papers_per_env_settings():
    assert ars.preset("Hopper-v5").reward_shift == 1.0 and ars.preset("Walker2d-v5").top_directions == 30
    assert not ars.preset("Swimmer-v5").normalize_obs  # V1 for Swimmer
    assert ars.preset("InvertedPendulum-v5") == ars.ARSConfig()
