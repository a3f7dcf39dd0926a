"""The adversarial imitation loop shared by COMPILER, COMPILER-E and GAIL (and, with a fixed
learned reward in the discriminator's place, the PPO phase of T-REX and D-REX).

One round: the PPO learner collects a rollout; every ``policy_updates_per_round``-th round
the discriminator takes ``updates`` minibatch steps against that rollout's (s, a); the
rollout's rewards become the discriminator's reward (env rewards are kept only to report
returns); PPO updates. The objective (which data, labels, weights; the reward form) is
the only thing the methods change (:mod:`vpil_data.imitation.objectives`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from vpil_data.envs.spec import EnvInfo
from vpil_data.formats.episode import state_action
from vpil_data.errors import InputError
from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer
from vpil_data.imitation.airl import AIRLConfig, AIRLDiscriminator, policy_rows
from vpil_data.imitation.cail import CAILDiscriminator
from vpil_data.imitation.objectives import AIRL, CAIL, Objective, REWARDS
from vpil_data.imitation.preferences import LEARNED, LearnedReward
from vpil_data.imitation.sampling import rollout_weights
from vpil_data.rl.ppo import PPO, PPOConfig, Rollout, preset
from vpil_data.rl.vec_env import VecEnv


@dataclass(frozen=True)
class AdversarialConfig:
    """Settings of the adversarial loop.

    Attributes:
        ppo: the policy learner.
        discriminator: its network and update.
        reward: policy reward from the logit: ``neg-log-d``, ``logit`` or ``sigmoid``;
            ``None`` takes the objective's own (−log D for the paper, σ for the reference).
        policy_updates_per_round: PPO updates per discriminator round (the reference
            code runs 3).
    """

    ppo: PPOConfig = field(default_factory=lambda: preset("default"))
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    reward: str | None = field(default=None, metadata={"choices": tuple(sorted(REWARDS))})
    policy_updates_per_round: int = 1

    def validate(self) -> None:
        if self.reward is not None and self.reward not in REWARDS:
            raise InputError(f"unknown reward {self.reward!r}: choose from {', '.join(REWARDS)}")
        if self.policy_updates_per_round < 1:
            raise InputError("policy_updates_per_round must be at least 1")
        self.ppo.validate()
        self.discriminator.validate()


class AdversarialTrainer:
    """K PPO learners and their discriminators (one pair per seed), advanced one rollout at a time.

    Solo training is K = 1; a seed's results do not depend on the seeds beside it (see
    :class:`~vpil_data.rl.ppo.PPO`). Seed ``s``'s discriminator is seeded with ``s + 1``.
    ``objective``: one for all seeds, or one per seed (differing in weights only: COMPILER-E
    seeds each with its own α̂).
    """

    def __init__(self, info: EnvInfo, sources: dict[str, np.ndarray], trajectories: dict[str, np.ndarray],
                 objective: Objective | Sequence[Objective], config: AdversarialConfig, total_steps: int,
                 seeds: int | Sequence[int], airl: AIRLConfig = AIRLConfig(),
                 labelled: Sequence[dict[int, float]] | None = None, confidence_learning_rate: float = 1e-2) -> None:
        config.validate()
        first = objective if isinstance(objective, Objective) else objective[0]
        learner = PPO(info, config.ppo, total_steps, seeds)
        discriminator_seeds = [seed + 1 for seed in learner.seeds]
        airl_form = (info.obs_dim, info.act_dim, config.ppo.gamma, airl.state_only)
        clipped_log_probability = airl.log_probability == "clipped"
        if first.name in (AIRL, CAIL):  # sources hold airl.demonstration_rows; the logit needs log π
            discriminator = (AIRLDiscriminator(sources, trajectories, objective, config.discriminator,
                                               discriminator_seeds, *airl_form) if first.name == AIRL else
                             CAILDiscriminator(sources, trajectories, objective, config.discriminator,
                                               discriminator_seeds, *airl_form, labelled, confidence_learning_rate))
            discriminator.log_policy = functools.partial(learner.log_probability, clipped=clipped_log_probability)
        else:
            discriminator = DiscriminatorTrainer(sources, trajectories, objective, config.discriminator,
                                                 discriminator_seeds)
        self._setup(info, config, learner, discriminator, config.reward or first.reward)
        self.clipped_log_probability = clipped_log_probability  # AIRL's policy rows: log π of the clipped action

    @classmethod
    def on_learned_reward(cls, info: EnvInfo, reward: LearnedReward, config: AdversarialConfig, total_steps: int,
                          seeds: int | Sequence[int]) -> "AdversarialTrainer":
        """PPO on a fixed learned reward (T-REX, D-REX): the same loop, its discriminator step a
        no-op; ``reward`` holds one learned reward per seed, in ``seeds``' order."""
        config.validate()
        trainer = cls.__new__(cls)
        trainer._setup(info, config, PPO(info, config.ppo, total_steps, seeds), reward, LEARNED)
        return trainer

    def _setup(self, info: EnvInfo, config: AdversarialConfig, learner: PPO,
               discriminator: DiscriminatorTrainer | LearnedReward, reward_kind: str) -> None:
        self.info, self.config, self.learner = info, config, learner
        self.discriminator = discriminator  # or the learned reward in its place
        self.reward_kind = reward_kind
        self.last_discriminator: list[dict[str, float]] = [{} for _ in learner.seeds]

    def round(self, envs: VecEnv) -> list[dict[str, float]]:
        """One round of every seed; returns each seed's diagnostics."""
        learner = self.learner
        start_lengths = learner.episode_length.copy()
        rollout = learner.collect(envs)
        samples = self._policy_samples(rollout)
        if learner.rollouts_done % self.config.policy_updates_per_round == 0:
            weights = []
            for k, episodes in enumerate(learner.episodes):
                recent = [length for _, _, length in episodes[-100:]]
                weights.append(rollout_weights(rollout.dones[:, k], start_lengths[k],
                                               float(np.mean(recent)) if recent else None, self.discriminator.sampling))
            self.last_discriminator = self.discriminator.update(samples, weights)
        rewards = self.discriminator.reward(samples, self.reward_kind)  # (K, n_steps * n_envs), time-major per seed
        rewards = np.swapaxes(rewards.reshape(learner.n_seeds, *rollout.env_rewards.shape[::2]), 0, 1)
        stats = learner.learn(rollout, rewards)
        return [{**stats[k], **self.last_discriminator[k], "imitation_reward": float(rewards[:, k].mean())}
                for k in range(learner.n_seeds)]

    def _policy_samples(self, rollout: Rollout) -> np.ndarray:
        """(K, n_steps * n_envs, ·) rows of each seed's rollout, as its discriminator scores them."""
        observations, actions = rollout.transitions()
        clipped = np.clip(actions, self.info.action_low, self.info.action_high)
        if not isinstance(self.discriminator, AIRLDiscriminator):
            return state_action(observations.reshape(-1, observations.shape[-1]), clipped.reshape(-1, clipped.shape[-1])
                                ).reshape(*observations.shape[:2], -1)
        following = np.concatenate([rollout.raw_obs[1:], self.learner.obs[None]])  # s' (n_steps, K, n_envs, obs)
        per_seed = lambda x: np.swapaxes(x, 0, 1).reshape(x.shape[1], -1, *x.shape[3:])  # noqa: E731
        if self.clipped_log_probability:  # log π of the action the env ran
            with torch.no_grad():
                log_probs = self.discriminator.log_policy(torch.as_tensor(observations), torch.as_tensor(clipped)).numpy()
        else:  # of the sample before clipping, as PPO drew it
            log_probs = per_seed(rollout.log_probs)
        return policy_rows(observations, clipped, per_seed(following), per_seed(rollout.dones), log_probs)

    def state(self, k: int = 0) -> dict:
        """Seed ``k``'s learner and discriminator: the dict a solo trainer of that seed saves."""
        return {"learner": self.learner.state(k), "discriminator": self.discriminator.state(k),
                "last_discriminator": self.last_discriminator[k]}

    def load_state(self, states: dict | Sequence[dict]) -> None:
        """Continue from :meth:`state`'s dicts, one per seed (a single dict for one seed)."""
        states = [states] if isinstance(states, dict) else list(states)
        self.learner.load_state([s["learner"] for s in states])
        self.discriminator.load_state([s["discriminator"] for s in states])
        self.last_discriminator = [s["last_discriminator"] for s in states]
