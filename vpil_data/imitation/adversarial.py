"""The adversarial imitation loop shared by COMPILER, COMPILER-E and GAIL.

One round: the PPO learner collects a rollout; every ``policy_updates_per_round``-th round
the discriminator takes ``updates`` minibatch steps against that rollout's (s, a); the
rollout's rewards become the discriminator's reward (env rewards are kept only to report
returns); PPO updates. The objective (which data, labels, weights; the reward form) is
the only thing the methods change (:mod:`vpil_data.imitation.objectives`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vpil_data.envs.spec import EnvInfo
from vpil_data.formats.episode import state_action
from vpil_data.errors import InputError
from vpil_data.imitation.discriminator import DiscriminatorConfig, DiscriminatorTrainer
from vpil_data.imitation.objectives import Objective, REWARDS
from vpil_data.imitation.sampling import rollout_weights
from vpil_data.rl.ppo import PPO, PPOConfig, preset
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
    """A PPO learner and a discriminator, advanced one rollout at a time."""

    def __init__(self, info: EnvInfo, sources: dict[str, np.ndarray], trajectories: dict[str, np.ndarray],
                 objective: Objective, config: AdversarialConfig, total_steps: int, seed: int) -> None:
        config.validate()
        self.info, self.objective, self.config = info, objective, config
        self.reward_kind = config.reward or objective.reward
        self.learner = PPO(info, config.ppo, total_steps, seed)
        self.discriminator = DiscriminatorTrainer(sources, trajectories, objective, config.discriminator, seed + 1)
        self.last_discriminator: dict[str, float] = {}

    def round(self, envs: VecEnv) -> dict[str, float]:
        start_lengths = self.learner.episode_length.copy()
        rollout = self.learner.collect(envs)
        observations, actions = rollout.transitions()
        samples = state_action(observations, actions, self.info.action_low, self.info.action_high)
        if self.learner.rollouts_done % self.config.policy_updates_per_round == 0:
            recent = [length for _, _, length in self.learner.episodes[-100:]]
            weights = rollout_weights(rollout.dones, start_lengths, float(np.mean(recent)) if recent else None,
                                      self.discriminator.sampling)
            self.last_discriminator = self.discriminator.update(samples, weights)
        rewards = self.discriminator.reward(samples, self.reward_kind).reshape(rollout.env_rewards.shape)
        stats = self.learner.learn(rollout, rewards)
        return {**stats, **self.last_discriminator, "imitation_reward": float(rewards.mean())}

    def state(self) -> dict:
        return {"learner": self.learner.state(), "discriminator": self.discriminator.state(),
                "last_discriminator": self.last_discriminator}

    def load_state(self, state: dict) -> None:
        self.learner.load_state(state["learner"])
        self.discriminator.load_state(state["discriminator"])
        self.last_discriminator = state["last_discriminator"]
