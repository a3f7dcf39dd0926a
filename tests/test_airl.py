"""AIRL: the shaped f, the f − log π logit and reward, and its rows of demonstrations and rollouts."""

import numpy as np
import pytest
import torch

from conftest import TINY_PPO
from vpil_data.imitation import airl, cail, objectives
from vpil_data.imitation.adversarial import AdversarialConfig, AdversarialTrainer
from vpil_data.imitation.discriminator import DiscriminatorConfig
from vpil_data.rl import ppo
from vpil_data.rl.policy import ActorCritic, PolicyConfig, StackedActorCritic
from vpil_data.rl.vec_env import VecEnv
from vpil_data.stages import annotate, train

OBS, ACT, GAMMA = 3, 2, 0.9


def trajectory(length, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(length, OBS)), rng.uniform(-1, 1, size=(length, ACT))


def discriminator(state_only=False, seeds=(0, 1)):
    observations, actions = trajectory(40)
    rows = airl.demonstration_rows(observations, actions, np.repeat([0, 1], 20))
    return airl.AIRLDiscriminator({objectives.GAMMA_PLUS: rows}, {objectives.GAMMA_PLUS: np.repeat([0, 1], 20)},
                                  objectives.airl(), DiscriminatorConfig(hidden=(16,)), list(seeds), OBS, ACT, GAMMA,
                                  state_only)


def test_demonstration_rows_follow_each_trajectory_and_end_it():
    observations, actions = trajectory(5)
    rows = airl.demonstration_rows(observations, actions, np.array([0, 0, 0, 1, 1]))
    following, end = rows[:, OBS + ACT:2 * OBS + ACT], rows[:, -1]
    assert end.tolist() == [0, 0, 1, 0, 1]
    assert np.array_equal(following[[0, 1, 3]], observations[[1, 2, 4]])  # s' is the next state of the same trajectory


@pytest.mark.parametrize("state_only", [False, True])
def test_the_shaping_term_telescopes_out_of_a_whole_episode(state_only):
    """Σ γ^t f_t = Σ γ^t g_t − h(s_0) over an episode that ends: h shapes, it does not reward."""
    network = discriminator(state_only).network
    observations, actions = trajectory(30, seed=1)
    rows = torch.as_tensor(airl.demonstration_rows(observations, actions, np.zeros(30, int)), dtype=torch.float32)
    rows = rows.expand(2, -1, -1)
    with torch.no_grad():
        f = network(rows)
        states = rows[..., :OBS]
        g = network.g(states if state_only else rows[..., :OBS + ACT])
        h0 = network.h(states[:, :1])[:, 0]
    discount = GAMMA ** torch.arange(30, dtype=torch.float32)
    assert torch.allclose((discount * f).sum(-1), (discount * g).sum(-1) - h0, atol=1e-4)
    assert not torch.allclose(f, g, atol=1e-3)  # h is there: only the sum loses it


def test_the_logit_and_reward_are_f_minus_log_pi():
    trainer = discriminator()
    observations, actions = trajectory(12, seed=2)
    log_pi = np.random.default_rng(3).normal(size=(2, 12))
    rows = airl.policy_rows(np.stack([observations] * 2), np.stack([actions] * 2),
                            np.stack([np.roll(observations, -1, 0)] * 2), np.zeros((2, 12)), log_pi)
    with torch.no_grad():
        f = trainer.network(torch.as_tensor(rows, dtype=torch.float32)).numpy()
    reward = trainer.reward(rows, "logit")
    assert np.allclose(reward, f - log_pi, atol=1e-5)
    d = 1 / (1 + np.exp(-reward))  # σ(z) is AIRL's D = exp f / (exp f + π)
    assert np.allclose(d, np.exp(f) / (np.exp(f) + np.exp(log_pi)), atol=1e-5)
    # the demonstrations' log π comes from the current policy, at each update
    calls = []
    trainer.log_policy = lambda s, a: calls.append(s.shape) or torch.full(s.shape[:2], 2.0)
    demo = trainer.sources[objectives.GAMMA_PLUS][:5].expand(2, -1, -1)
    assert torch.allclose(trainer._logits(objectives.GAMMA_PLUS, demo), trainer.network(demo) - 2.0)
    trainer.update(rows)
    assert calls[-1] == (2, trainer.config.batch_size, OBS)


def test_airl_refuses_a_gradient_penalty():
    with pytest.raises(Exception, match="gradient penalty"):
        airl.AIRLDiscriminator({}, {}, objectives.airl(), DiscriminatorConfig(gradient_penalty=1.0), [0], OBS, ACT,
                               GAMMA, False)


def test_the_clipped_log_probability_is_a_distribution_over_the_bounded_actions():
    policy = StackedActorCritic([ActorCritic(1, 1, PolicyConfig(), generator=torch.Generator().manual_seed(0))])
    low, high = np.array([-1.0]), np.array([1.0])
    inside = torch.linspace(-1, 1, 20_001, dtype=torch.float64)[1:-1]
    for mean, log_std in [(0.0, -1.0), (0.3, 0.0), (-0.8, 1.5), (2.0, 0.5)]:
        policy.log_std.data.fill_(log_std)
        at = lambda actions: policy.clipped_log_prob(torch.full((1, len(actions), 1), mean, dtype=torch.float64),  # noqa: E731
                                                     torch.as_tensor(actions, dtype=torch.float64).reshape(1, -1, 1),
                                                     low, high)[0]
        density = at(inside).detach().exp()
        mass_at_bounds = at([-1.0, 1.0]).detach().exp()
        # the density inside integrates with the masses at the bounds to one
        assert float(torch.trapezoid(density, inside) + mass_at_bounds.sum()) == pytest.approx(1.0, abs=1e-4)
        normal = torch.distributions.Normal(mean, float(np.exp(log_std)))
        assert torch.allclose(mass_at_bounds, torch.stack([normal.cdf(torch.tensor(-1.0)), 1 - normal.cdf(torch.tensor(1.0))]
                                                          ).double(), atol=1e-6)
        assert torch.allclose(at(inside[::1000]).detach(), normal.log_prob(inside[::1000]).double(), atol=1e-6)
    # past the bounds a wider Gaussian earns no more −log π: what made sampled-density AIRL widen
    policy.log_std.data.fill_(3.0)
    samples = torch.randn(1, 10_000, 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * np.exp(3.0)
    bonus = lambda log_pi: float(-log_pi.detach().mean())  # noqa: E731
    zeros = torch.zeros_like(samples)
    clipped = bonus(policy.clipped_log_prob(zeros, samples.clamp(-1, 1), low, high))
    unclipped = bonus(policy.log_prob(zeros, samples))
    assert clipped < 2 * np.log(2) < unclipped - 2


@pytest.mark.parametrize("log_probability", ["clipped", "sampled"])
def test_the_rollouts_rows_carry_next_states_ends_and_log_probabilities(pipeline, log_probability):
    store, _, pool = pipeline
    annotation = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=2, name="airl-ann"), store).artifact
    gamma, spec = annotation.gamma(), pool.env
    info = spec.describe()
    rows = airl.demonstration_rows(gamma.plus.observations, gamma.plus.actions, gamma.plus.trajectories)
    config = AdversarialConfig(ppo=ppo.preset("default", **TINY_PPO))
    learner = ppo.PPO(info, config.ppo, 10_000, [0, 1])
    discriminator = airl.AIRLDiscriminator({objectives.GAMMA_PLUS: rows}, {objectives.GAMMA_PLUS: gamma.plus.trajectories},
                                           objectives.airl(), config.discriminator, [1, 2], info.obs_dim, info.act_dim,
                                           config.ppo.gamma, False)
    discriminator.follow(learner, clipped_log_probability=log_probability == "clipped")
    trainer = AdversarialTrainer.single(learner, discriminator, config, objectives.airl().reward)
    trainer.learner.policy.log_std.data.fill_(np.log(4 * info.action_high.max()))  # so that many samples are clipped
    with VecEnv(spec, 2 * config.ppo.n_envs, 1) as envs:
        trainer.learner.start(envs)
        rollout = trainer.learner.collect(envs)
    samples = trainer.source.policy_samples(rollout, trainer.learner)  # (K, n_steps * n_envs, ·), time-major per seed
    n_steps, n_envs, o, a = config.ppo.n_steps, config.ppo.n_envs, info.obs_dim, info.act_dim
    observations, actions = rollout.transitions()
    clipped = np.clip(actions, info.action_low, info.action_high)
    assert (clipped != actions).any(axis=-1).mean() > 0.3
    with torch.no_grad():  # the demonstrations' log π: the same function, on their (clipped) actions
        of_clipped = trainer.source.log_policy(torch.as_tensor(observations), torch.as_tensor(clipped)).numpy()
        assert np.allclose(of_clipped, trainer.learner.log_probability(
            torch.as_tensor(observations), torch.as_tensor(clipped), clipped=log_probability == "clipped").numpy())
    for k in range(2):
        grid = samples[k].reshape(n_steps, n_envs, -1)
        if log_probability == "sampled":  # the density PPO drew the sample with
            assert np.array_equal(grid[..., -1], rollout.log_probs[:, k])
        else:  # of the action the env ran, as the demonstrations' is
            assert np.allclose(samples[k, :, -1], of_clipped[k], atol=1e-5)
            assert not np.allclose(grid[..., -1], rollout.log_probs[:, k], atol=1e-3)
        assert np.array_equal(grid[..., 2 * o + a], rollout.dones[:, k])
        going = rollout.dones[:-1, k] == 0
        assert np.array_equal(grid[:-1, :, o + a:2 * o + a][going], rollout.raw_obs[1:, k][going])
        assert np.array_equal(grid[-1, :, o + a:2 * o + a][rollout.dones[-1, k] == 0],
                              trainer.learner.obs[k][rollout.dones[-1, k] == 0])
    assert trainer.parts[0].reward_kind == "logit"


def test_the_log_probability_setting_stays_out_of_the_fingerprint_at_its_default(pipeline):
    store, _, pool = pipeline
    annotation = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 4, seed=2, name="airl-ann"), store).artifact

    def plan(**settings):
        return train._plan(train.TrainConfig(annotation.ref, method="airl", airl=airl.AIRLConfig(**settings)), store)

    default, clipped = plan(), plan(log_probability="clipped")
    assert default.plain["airl"] == {"state_only": False}  # the config AIRL runs had before the setting
    assert clipped.plain["airl"] == {"state_only": False, "log_probability": "clipped"}
    assert default.fingerprint != clipped.fingerprint
    with pytest.raises(Exception, match="log_probability must be one of sampled, clipped"):
        train.TrainConfig(annotation.ref, method="airl", airl=airl.AIRLConfig(log_probability="exact")).validate()


# -- CAIL ----------------------------------------------------------------------------------------------


def test_cail_confidence_moves_toward_the_labelled_experts():
    """Experts act at +1, the others at −1; two of each are labelled. The look-ahead ranking
    loss lowers the confidence of the non-experts, unlabelled ones included."""
    rng = np.random.default_rng(0)
    n, length = 12, 20
    expert = np.arange(n) < 6
    observations = rng.normal(size=(n * length, OBS))
    actions = np.repeat(np.where(expert, 0.8, -0.8), length)[:, None] * np.ones((1, ACT)) + rng.normal(0, 0.1, (n * length, ACT))
    trajectories = np.repeat(np.arange(n), length)
    rows = airl.demonstration_rows(observations, actions, trajectories)
    labelled = {0: 100.0, 1: 90.0, 6: 10.0, 7: 5.0}
    trainer = cail.CAILDiscriminator({objectives.DEMONSTRATIONS: rows}, {objectives.DEMONSTRATIONS: trajectories},
                                     objectives.cail(), DiscriminatorConfig(hidden=(16,), learning_rate=1e-2), [0, 1],
                                     OBS, ACT, GAMMA, False, [labelled, labelled], 0.05)
    trainer.log_policy = lambda s, a: torch.zeros(s.shape[:2])
    policy = airl.policy_rows(rng.normal(size=(2, 400, OBS)), rng.uniform(-1, 1, (2, 400, ACT)),
                              rng.normal(size=(2, 400, OBS)), np.zeros((2, 400)), np.zeros((2, 400)))
    for _ in range(15):
        trainer.update(policy)
    beta = trainer.confidence.detach().numpy()
    unlabelled = np.array([t not in labelled for t in range(n)])
    for k in range(2):
        assert beta[k, expert & unlabelled].mean() > beta[k, ~expert & unlabelled].mean() + 0.2, beta[k]
    assert trainer.summary(0)["labelled_trajectories"] == [0, 1, 6, 7]


def test_cail_reads_the_truth_of_its_labelled_few_only(pipeline, monkeypatch):
    from test_train import tiny_train  # noqa: PLC0415 - the stage's tiny config
    from vpil_data.imitation.method import MethodData
    from vpil_data.kinds import Pool
    from vpil_data.stages import train

    store, _, pool = pipeline
    annotation = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 6, seed=3, name="cail-ann"), store).artifact
    first = train.run(tiny_train(annotation, "cail", name="cail-a"), store).artifact
    labelled = first.metrics.extra["labelled_trajectories"]
    plus, minus = annotation.gamma_episodes()
    drawn = {(plus + minus)[t] for t in labelled}
    assert len(labelled) == 2 and first.metrics.extra["confidence"]  # 5 % of 6, at least two; recorded
    table = Pool.episodes

    def without_the_rest(self):  # every other episode's return and tier blanked out
        return [row if row["id"] in drawn else {**row, "return": float("nan"), "tier": "unknown"} for row in table(self)]

    monkeypatch.setattr(Pool, "episodes", without_the_rest)
    monkeypatch.setattr(MethodData, "expert_episodes", lambda *a: pytest.fail("CAIL read the expert tier"))
    again = train.run(tiny_train(annotation, "cail", name="cail-b"), store, force=True).artifact
    for key in ("confidence", "labelled_trajectories", "final_return_mean", "train_return_last100"):
        assert again.manifest["metrics"][key] == first.manifest["metrics"][key]
