"""T-REX's reward learning, D-REX's noise rankings, and the trex / drex / compiler-e-km methods."""

import dataclasses

import numpy as np
import pytest
import torch

from conftest import TINY_PPO
from test_train import Killed, kill_at
from vpil_data import api
from vpil_data.artifacts import Store
from vpil_data.errors import InputError
from vpil_data.imitation import airl, noise_ranking, preferences, ssrr
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.imitation.noise_ranking import NoiseRankingConfig
from vpil_data.imitation.preferences import PreferenceConfig, Ranked, RewardEnsemble
from vpil_data.kinds import AlphaEstimate
from vpil_data.nn import threads
from vpil_data.rl import ppo
from vpil_data.stages import annotate, train

pytestmark = pytest.mark.xdist_group("preferences")  # one worker builds the module's fixtures, not both

SMALL_REWARD = PreferenceConfig(ensemble=2, hidden=(32, 32), pairs=200, iterations=150)
TINY = AdversarialConfig(ppo=ppo.preset("default", **TINY_PPO))


@pytest.fixture(scope="module")
def annotation(pipeline):
    store, _, pool = pipeline
    return annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=2, name="pref-ann"), store).artifact


def tiny(annotation, method, **overrides):
    settings = dict(steps=1024, eval_every=512, eval_episodes=2, checkpoint_every=512, adversarial=TINY,
                    preference=SMALL_REWARD, noise_ranking=NoiseRankingConfig(levels=(0.0, 0.5, 1.0), rollouts_per_level=2))
    return train.TrainConfig(annotation.ref, method, **(settings | overrides))


# -- T-REX ----------------------------------------------------------------------------------------


def spearman(a, b) -> float:
    """Spearman's rank correlation of two samples without ties: Pearson's on their ranks."""
    ranks = lambda x: np.argsort(np.argsort(x)).astype(float)  # noqa: E731
    return float(np.corrcoef(ranks(a), ranks(b))[0, 1])


def test_bradley_terry_loss_of_a_pair_of_known_returns():
    worse, better = torch.tensor([1.0, 3.0]), torch.tensor([3.0, 1.0])
    loss = preferences.bradley_terry_loss(worse, better)
    # -log(e^3 / (e^1 + e^3)) when the better snippet has the higher return, and the reverse
    assert loss.tolist() == pytest.approx([np.log1p(np.exp(-2.0)), np.log1p(np.exp(2.0))])
    returns = torch.tensor([1.0, 3.0], requires_grad=True)  # (worse, better)
    preferences.bradley_terry_loss(returns[0], returns[1]).backward()
    assert returns.grad[0] > 0 > returns.grad[1]  # descent raises the better return, lowers the worse


def test_snippet_pairs_put_the_better_trajectory_second_and_respect_lengths_and_margin():
    rng = np.random.default_rng(0)
    groups = [(float(rank), [np.full((length, 1), float(rank)) for length in (5, 60)]) for rank in range(4)]
    ranked = Ranked.from_groups(groups, min_margin=2.0)
    rows, mask = preferences.snippet_pairs(ranked, 300, 40, rng)
    ranks = ranked.features[rows[..., 0], 0]  # each row's feature is its trajectory's rank: (pairs, 2)
    first, second = ranks[:, 0], ranks[:, 1]
    assert (second - first >= 2.0).all()  # better second, and at least the margin apart
    lengths = mask.sum(-1)
    assert set(np.unique(lengths)) == {5.0, 40.0}  # whole short trajectories, 40-step snippets of long ones
    for p, side in zip(*np.nonzero(mask[..., 0])):  # a snippet never leaves its trajectory (ids differ by length)
        chosen = rows[p, side, mask[p, side] > 0]
        assert (np.diff(chosen) == 1).all() and (ranked.features[chosen, 0] == ranked.features[chosen[0], 0]).all()
    with pytest.raises(InputError, match="two ranks"):
        Ranked.from_groups([(1.0, [np.zeros((3, 1))])])


@pytest.fixture(scope="module")
def swimmer_pool(tmp_path_factory):
    """Swimmer episodes of the three built-in tiers: every episode runs 1,000 steps, so a
    return says how far the swimmer went, not how long it lived."""
    store = Store(tmp_path_factory.mktemp("swimmer") / "store")
    return api.collect(store, demonstrators="builtin/swimmer", episodes=10, seed=3)


def test_trex_reward_ranks_held_out_pool_episodes_by_their_true_return(swimmer_pool):
    pool = swimmer_pool
    episodes = pool.episodes()
    ids = [e["id"] for e in episodes]
    returns = {e["id"]: e["return"] for e in episodes}
    train_ids, held_out = ids[0::2], ids[1::2]
    observations = lambda i: pool.transitions([i]).observations  # noqa: E731
    ranked = Ranked.from_groups([(returns[i], [observations(i)]) for i in train_ids])
    data = np.concatenate([observations(i) for i in train_ids])
    config = dataclasses.replace(SMALL_REWARD, iterations=300, label_noise=0.0)
    ensemble = RewardEnsemble(data.shape[1], data.mean(0), data.std(0) + 1e-6, config, [0])
    with threads(1):
        fit, = ensemble.fit(ranked)
    predicted = [float(ensemble.rewards(observations(i)[None]).mean(1).sum()) for i in held_out]
    rho = spearman(predicted, [returns[i] for i in held_out])
    # snippets of 40 steps are ranked by their whole episode's return, so many pairs are close calls
    assert fit["reward_validation_accuracy"] > 0.6
    assert rho >= 0.8, (rho, predicted, [returns[i] for i in held_out])


def test_learned_reward_is_scaled_by_its_running_std_clipped_and_averaged():
    config = dataclasses.replace(SMALL_REWARD, reward_clip=2.0)
    ensemble = RewardEnsemble(3, np.zeros(3), np.ones(3), config, [0, 1])
    reward = preferences.LearnedReward(ensemble, obs_dim=3, fitted=[{}, {}])
    samples = np.random.default_rng(0).normal(size=(2, 4000, 5)) * 50  # (K, n, obs + act); actions ignored
    out = reward.reward(samples)
    raw = ensemble.rewards(samples[..., :3]).numpy()
    scale = raw.std(-1, keepdims=True)  # one batch: the running std is this batch's std
    expected = np.clip(raw / scale, -2.0, 2.0).mean(1)
    assert out.shape == (2, 4000) and np.allclose(out, expected, atol=1e-3)
    assert np.abs(out).max() <= 2.0
    with pytest.raises(InputError, match="one form"):
        reward.reward(samples, "neg-log-d")


# -- D-REX ----------------------------------------------------------------------------------------


class Constant:
    def act(self, obs, deterministic=True, generator=None):
        return np.full((len(obs), 1), 0.5)


def test_drex_noise_schedule_and_epsilon_greedy_actions():
    assert NoiseRankingConfig().levels == tuple(round(0.05 * i, 2) for i in range(20))  # the authors' 0 to 0.95
    assert NoiseRankingConfig().rollouts_per_level == 5
    low, high = np.array([-3.0]), np.array([3.0])
    generator = torch.Generator().manual_seed(0)
    for epsilon in (0.0, 0.3, 1.0):
        actions = noise_ranking.EpsilonGreedy(Constant(), epsilon, low, high).act(np.zeros((20_000, 2)),
                                                                                   generator=generator)
        random = actions[:, 0] != 0.5
        assert random.mean() == pytest.approx(epsilon, abs=0.015)
        assert (actions >= low).all() and (actions <= high).all()
        if epsilon:
            assert actions[random, 0].std() == pytest.approx(6 / np.sqrt(12), rel=0.05)  # uniform in the bounds
    with pytest.raises(InputError, match="distinct"):
        NoiseRankingConfig(levels=(0.5, 0.5)).validate()


def test_drex_rollouts_are_reproducible_and_ranked_by_noise(pipeline):
    _, trained, pool = pipeline
    policy = trained.policy("expert")
    config = NoiseRankingConfig(levels=(0.0, 1.0), rollouts_per_level=3)
    first = noise_ranking.noisy_rollouts([policy], [7], pool.env, config)
    again = noise_ranking.noisy_rollouts([policy], [7], pool.env, config)
    levels, = first
    assert [level.epsilon for level in levels] == [0.0, 1.0]
    assert all(len(level.observations) == len(level.returns) == 3 for level in levels)
    for a, b in zip(levels, again[0]):
        assert a.returns == b.returns and all(np.array_equal(x, y) for x, y in zip(a.observations, b.observations))
    ranked = noise_ranking.ranked_by_noise(levels, config, include_action=False)
    assert sorted(set(ranked.ranks)) == [-1.0, 0.0]  # less noise ranks higher
    assert (ranked.lengths == [len(o) for level in levels for o in level.observations]).all()


# -- the methods ------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["trex", "drex"])
def test_learned_reward_methods_train_evaluate_and_resume(pipeline, annotation, method, monkeypatch):
    store, _, _ = pipeline
    config = tiny(annotation, method, steps=1536, name=f"{method}-whole")
    art = train.run(config, store).artifact
    m = art.manifest["metrics"]
    assert m["method"] == method and m["env_steps"] == 1536 and 0 <= m["reward_validation_accuracy"] <= 1
    gamma = annotation.gamma()
    assert m["demonstration_trajectories"] == {"gamma_plus": len(gamma.plus_episodes),
                                               "gamma_minus": len(gamma.minus_episodes)}
    if method == "drex":
        assert m["noise_levels"] == [0.0, 0.5, 1.0] and len(m["noise_returns_mean"]) == 3
    # killed after its first checkpoint, the run resumes with the reward it had learned, not a new one
    stopped = dataclasses.replace(config, name=f"{method}-resumed")
    with pytest.raises(Killed):
        train.run(stopped, store, progress=kill_at(1024))
    monkeypatch.setattr(RewardEnsemble, "fit", lambda *a, **k: pytest.fail("the reward was learned again"))
    monkeypatch.setattr(noise_ranking, "train_bc", lambda *a, **k: pytest.fail("the clone was trained again"))
    resumed = train.run(stopped, store, resume=True).artifact
    assert resumed.metrics.env_steps == 1536
    for key in ("reward_validation_accuracy", "reward_train_loss", "noise_returns_mean"):
        assert resumed.metrics.extra.get(key) == m.get(key)


def test_settings_a_method_does_not_read_stay_out_of_its_fingerprint(pipeline, annotation):
    store, _, _ = pipeline
    plan = lambda config: train._plan(config, store)  # noqa: E731
    gail, changed = tiny(annotation, "gail"), tiny(annotation, "gail", preference=PreferenceConfig(ensemble=5))
    assert "preference" not in plan(gail).plain and "noise_ranking" not in plan(gail).plain
    assert plan(gail).fingerprint == plan(changed).fingerprint
    trex = tiny(annotation, "trex")
    assert "noise_ranking" not in plan(trex).plain
    assert plan(trex).fingerprint != plan(dataclasses.replace(trex, preference=PreferenceConfig(ensemble=5))).fingerprint


def test_compiler_e_km_estimates_alpha_with_the_kernel_mean_estimator(pipeline, annotation):
    store, _, _ = pipeline
    policy = api.train(store, annotation=annotation, method="compiler-e-km", steps=512, eval_every=512,
                       eval_episodes=2, adversarial=TINY, accept_flagged_alpha=True)  # a tiny annotation's α̂: a guess
    estimate = AlphaEstimate.resolve(store, policy.config["alpha_estimate"])
    assert estimate.config["estimator"] == "km1" and policy.metrics.alpha == estimate.alpha
    bbe = api.estimate_alpha(store, annotation=annotation, estimator="bbe", seed=1)
    with pytest.raises(InputError, match="made by km1 or km2"):
        api.train(store, annotation=annotation, method="compiler-e-km", alpha_estimate=bbe, steps=512, adversarial=TINY,
                  accept_flagged_alpha=True)


# -- SSRR -------------------------------------------------------------------------------------------


def test_ssrr_fits_the_noise_performance_sigmoid_of_synthetic_returns():
    true = ssrr.Sigmoid(c=900.0, k=12.0, x0=0.45, b=-100.0)
    levels = np.repeat(np.arange(0, 1.0, 0.05), 5)
    returns = true(levels) + np.random.default_rng(0).normal(0, 30, len(levels))
    fitted = ssrr.fit_sigmoid(levels, returns)
    grid = np.linspace(0, 0.95, 50)
    assert np.abs(fitted(grid) - true(grid)).max() < 60  # within two noise σ everywhere, on a range of 900
    assert fitted.x0 == pytest.approx(0.45, abs=0.05) and fitted(0.0) > fitted(0.95)


def test_ssrr_regression_fits_snippet_returns_to_their_share_of_the_curve():
    rng = np.random.default_rng(1)
    # each trajectory's states say its target: the regression must learn r(s) = s[0]
    groups = [(float(10 * t), [np.full((50, 1), t / 50.0) + rng.normal(0, 0.01, (50, 1))]) for t in range(1, 6)]
    ranked = Ranked.from_groups(groups)
    config = dataclasses.replace(SMALL_REWARD, iterations=400, l2=0.0, learning_rate=3e-3, snippet_length=10)
    ensemble = RewardEnsemble(1, np.zeros(1), np.ones(1), config, [0])
    with threads(1):
        ensemble.fit(ranked, regression=True)
    for rank, (rows,) in groups:  # a whole trajectory's predicted return is its target
        assert float(ensemble.rewards(rows[None]).mean(1).sum()) == pytest.approx(rank, rel=0.15)


def test_ssrr_starts_from_an_airl_run_of_the_same_annotation(pipeline, annotation):
    store, _, _ = pipeline
    config = tiny(annotation, "ssrr", steps=512, eval_every=512)
    result, = api.run_seeds(config, [0], store)
    policy = result.artifact
    initial = policy.input(train.Policy)
    assert initial.config["method"] == "airl" and policy.config["initial_reward"] == initial.ref
    assert initial.config["steps"] == policy.config["steps"]  # the same budget
    m = policy.metrics.extra
    assert m["initial_reward"] == initial.ref and len(m["initial_returns"]) == 3 * 2
    shaped = airl.load_reward(initial.reward_record())  # AIRL's f, kept with its policy
    assert m["sigmoid"]["c"] != 0 and shaped.obs_dim == pool_obs_dim(annotation)
    with pytest.raises(InputError, match="not trained by airl"):
        train.run(dataclasses.replace(config, initial_reward=policy.ref), store)
    with pytest.raises(InputError, match="keeps no learned reward"):
        policy.reward_record()


def test_ssrr_records_the_sigmoid_of_its_own_points_and_it_falls_with_the_noise(pipeline, annotation, monkeypatch):
    store, _, _ = pipeline
    scored = []

    def calm(shaped, observations, actions):  # a stand-in initial reward: calmer actions score higher
        scored.append(-float(np.abs(actions).mean()))
        return scored[-1]

    monkeypatch.setattr(ssrr, "episode_return", calm)
    levels = (0.0, 0.25, 0.5, 0.75, 1.0)
    config = tiny(annotation, "ssrr", steps=512, eval_every=512, seed=7, name="ssrr-sigmoid",
                  noise_ranking=NoiseRankingConfig(levels=levels, rollouts_per_level=3))
    result, = api.run_seeds(config, [7], store)
    m = result.artifact.metrics.extra
    assert m["noise_levels"] == list(levels) and m["initial_returns"] == scored  # the points are the rollouts' scores
    noise, returns = np.repeat(levels, 3), np.array(m["initial_returns"])
    curve = ssrr.Sigmoid(**m["sigmoid"])
    assert np.mean((returns - curve(noise)) ** 2) < 0.25 * np.var(returns)  # it fits the points it records
    grid = curve(np.linspace(0, 1, 21))
    assert grid[0] > grid[-1] and np.all(np.diff(grid) <= 1e-9)  # and falls as the noise grows


def pool_obs_dim(annotation):
    return annotation.pool().env.describe().obs_dim


def test_ssrr_resumes_a_run_stopped_in_its_airl_phase(pipeline, annotation):
    store, _, _ = pipeline
    config = dict(steps=1536, eval_every=512, eval_episodes=2, checkpoint_every=512, adversarial=TINY,
                  preference=SMALL_REWARD, noise_ranking=NoiseRankingConfig(levels=(0.0, 1.0), rollouts_per_level=2),
                  seed=4, name="ssrr-stopped")
    with pytest.raises(Killed):  # the first 'train' progress is AIRL's
        api.train(store, annotation=annotation, method="ssrr", progress=kill_at(1024), **config)
    assert not [p for p in store.list("policy") if p.config.get("method") == "airl" and p.config["seed"] == 4]
    policy = api.train(store, annotation=annotation, method="ssrr", resume=True, **config)
    initial = policy.input(train.Policy)
    assert initial.metrics.env_steps == 1536 and policy.metrics.env_steps == 1536
