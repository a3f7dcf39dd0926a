"""The adversarial imitation loop shared by COMPILER, COMPILER-E and GAIL (and, with a fixed
learned reward in the discriminator's place, the PPO phase of T-REX and D-REX).

One round: the PPO learner collects a rollout; every ``policy_updates_per_round``-th round
the discriminator takes ``updates`` minibatch steps against that rollout's (s, a); the
rollout's rewards become the discriminator's reward (env rewards are kept only to report
returns); PPO updates. The objective (which data, labels, weights; the reward form) is
the only thing the methods change (:mod:`vpil_data.imitation.objectives`).

The loop knows its reward source only through :class:`RewardSource`: the discriminators
(GAIL's, AIRL's, CAIL's) and the learned rewards of T-REX, D-REX and SSRR each satisfy it,
and each turns a rollout into the rows it scores itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np

from vpil_data.errors import InputError
from vpil_data.imitation.discriminator import DiscriminatorConfig
from vpil_data.imitation.objectives import REWARDS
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


class RewardSource(Protocol):
    """What the adversarial loop asks of its reward: K members, one per seed, advanced together.

    Attributes:
        sampling: how :meth:`update` weighs the policy's rows (``episode`` or ``transition``;
            :mod:`vpil_data.imitation.sampling`).
    """

    sampling: str

    def policy_samples(self, rollout: Rollout, learner: PPO) -> np.ndarray:
        """(K, n_steps * n_envs, ·): each member's rollout rows, in the form :meth:`reward` scores."""

    def update(self, samples: np.ndarray, weights: Sequence[np.ndarray | None]) -> list[dict[str, float]]:
        """Learn from the policy's rows (a fixed reward learns nothing); each member's diagnostics."""

    def reward(self, samples: np.ndarray, kind: str) -> np.ndarray:
        """(K, n): each member's policy reward of its rows, in the form ``kind``."""

    def state(self, k: int = 0) -> dict:
        """Member ``k``'s state, as a solo run of its seed saves it."""

    def load_state(self, states: dict | Sequence[dict]) -> None:
        """Continue from :meth:`state`'s dicts, one per member."""

    def summary(self, k: int) -> dict[str, object]:
        """What member ``k``'s artifact records of the source at the end."""

    def record(self, k: int) -> dict | None:
        """The learned reward member ``k``'s artifact keeps (AIRL's f), or None."""


class AdversarialTrainer:
    """K PPO learners and their reward sources (one pair per seed), advanced one rollout at a time.

    Solo training is K = 1; a seed's results do not depend on the seeds beside it (see
    :class:`~vpil_data.rl.ppo.PPO`).

    Args:
        learner: the K members' PPO learner.
        source: their reward source (a :class:`RewardSource`), in the learner's seed order.
        config: the loop's settings.
        reward_kind: the policy reward the source gives (``config.reward`` overrides it).
    """

    def __init__(self, learner: PPO, source: RewardSource, config: AdversarialConfig, reward_kind: str) -> None:
        config.validate()
        self.learner, self.source, self.config = learner, source, config
        self.reward_kind = config.reward or reward_kind
        self.last_discriminator: list[dict[str, float]] = [{} for _ in learner.seeds]
        self.last_stats: list[dict[str, float]] = [{} for _ in learner.seeds]

    def round(self, envs: VecEnv) -> list[dict[str, float]]:
        """One round of every seed; returns each seed's diagnostics (kept in :attr:`last_stats`)."""
        learner = self.learner
        start_lengths = learner.episode_length.copy()
        rollout = learner.collect(envs)
        samples = self.source.policy_samples(rollout, learner)
        if learner.rollouts_done % self.config.policy_updates_per_round == 0:
            weights = []
            for k, episodes in enumerate(learner.episodes):
                recent = [length for _, _, length in episodes[-100:]]
                weights.append(rollout_weights(rollout.dones[:, k], start_lengths[k],
                                               float(np.mean(recent)) if recent else None, self.source.sampling))
            self.last_discriminator = self.source.update(samples, weights)
        rewards = self.source.reward(samples, self.reward_kind)  # (K, n_steps * n_envs), time-major per seed
        rewards = np.swapaxes(rewards.reshape(learner.n_seeds, *rollout.env_rewards.shape[::2]), 0, 1)
        stats = learner.learn(rollout, rewards)
        self.last_stats = [{**stats[k], **self.last_discriminator[k], "imitation_reward": float(rewards[:, k].mean())}
                           for k in range(learner.n_seeds)]
        return self.last_stats

    def state(self, k: int = 0) -> dict:
        """Seed ``k``'s learner and reward source: the dict a solo trainer of that seed saves."""
        return {"learner": self.learner.state(k), "discriminator": self.source.state(k),
                "last_discriminator": self.last_discriminator[k]}

    def load_state(self, states: dict | Sequence[dict]) -> None:
        """Continue from :meth:`state`'s dicts, one per seed (a single dict for one seed)."""
        states = [states] if isinstance(states, dict) else list(states)
        self.learner.load_state([s["learner"] for s in states])
        self.source.load_state([s["discriminator"] for s in states])
        self.last_discriminator = [s["last_discriminator"] for s in states]
