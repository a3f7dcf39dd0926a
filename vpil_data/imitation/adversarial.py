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


@dataclass
class Part:
    """Members of a learner that share one reward source: all of a solo run or a ``--seeds``
    batch, one (method, annotation) of a row.

    Attributes:
        members: their indices among the learner's members, in the source's order.
        source: their reward source (a :class:`RewardSource` of ``len(members)`` members).
        reward_kind: the policy reward it gives them (``config.reward``, else the source's own).
        policy_updates_per_round: their ``policy_updates_per_round``.
    """

    members: list[int]
    source: RewardSource
    reward_kind: str
    policy_updates_per_round: int = 1

    @classmethod
    def of(cls, members: Sequence[int], source: RewardSource, config: AdversarialConfig, reward_kind: str) -> "Part":
        config.validate()
        return cls([int(k) for k in members], source, config.reward or reward_kind, config.policy_updates_per_round)


class AdversarialTrainer:
    """K PPO learners and their reward sources, advanced one rollout at a time.

    The K members are a solo run (K = 1), a run's seeds, or a row of a sweep (its methods,
    α and seeds: one :class:`Part` per method and annotation); a member's results do not
    depend on the members beside it (see :class:`~vpil_data.rl.ppo.PPO`).

    Args:
        learner: the K members' PPO learner.
        parts: which members each reward source serves; together every member once.
    """

    def __init__(self, learner: PPO, parts: Sequence[Part]) -> None:
        self.learner, self.parts = learner, list(parts)
        owned = sorted(k for part in self.parts for k in part.members)
        if owned != list(range(learner.n_seeds)):
            raise InputError(f"the parts of an adversarial trainer hold members {owned}, not each of "
                             f"{learner.n_seeds} once")
        self._views = [learner.of_members(part.members) for part in self.parts]
        self._where = {k: (p, i) for p, part in enumerate(self.parts) for i, k in enumerate(part.members)}
        self.last_discriminator: list[dict[str, float]] = [{} for _ in learner.seeds]
        self.last_stats: list[dict[str, float]] = [{} for _ in learner.seeds]

    @classmethod
    def single(cls, learner: PPO, source: RewardSource, config: AdversarialConfig, reward_kind: str
               ) -> "AdversarialTrainer":
        """Every member of ``learner`` on one reward source (a run, or a run's seeds)."""
        return cls(learner, [Part.of(range(learner.n_seeds), source, config, reward_kind)])

    @property
    def source(self) -> RewardSource:
        """The reward source, where one serves every member."""
        if len(self.parts) != 1:
            raise AttributeError("a trainer of several parts has one source per part: see .parts")
        return self.parts[0].source

    def round(self, envs: VecEnv) -> list[dict[str, float]]:
        """One round of every member; returns each one's diagnostics (kept in :attr:`last_stats`)."""
        learner = self.learner
        start_lengths = learner.episode_length.copy()
        rollout = learner.collect(envs)
        given = []  # each part's (members, n_steps * n_envs) rewards, time-major per member
        for part, view in zip(self.parts, self._views):
            mine = rollout if len(self.parts) == 1 else rollout.of_members(part.members)
            samples = part.source.policy_samples(mine, view)
            if learner.rollouts_done % part.policy_updates_per_round == 0:
                weights = []
                for k in part.members:
                    recent = [length for _, _, length in learner.episodes[k][-100:]]
                    weights.append(rollout_weights(rollout.dones[:, k], start_lengths[k],
                                                   float(np.mean(recent)) if recent else None, part.source.sampling))
                for k, stats in zip(part.members, part.source.update(samples, weights)):
                    self.last_discriminator[k] = stats
            given.append(part.source.reward(samples, part.reward_kind))
        rewards = given[0] if len(given) == 1 else np.empty((learner.n_seeds, given[0].shape[1]), np.result_type(*given))
        for part, values in zip(self.parts, given if len(given) > 1 else []):
            rewards[part.members] = values
        rewards = np.swapaxes(rewards.reshape(learner.n_seeds, *rollout.env_rewards.shape[::2]), 0, 1)
        stats = learner.learn(rollout, rewards)
        self.last_stats = [{**stats[k], **self.last_discriminator[k], "imitation_reward": float(rewards[:, k].mean())}
                           for k in range(learner.n_seeds)]
        return self.last_stats

    def state(self, k: int = 0) -> dict:
        """Member ``k``'s learner and reward source: the dict a solo trainer of it saves."""
        part, i = self._where[k]
        return {"learner": self.learner.state(k), "discriminator": self.parts[part].source.state(i),
                "last_discriminator": self.last_discriminator[k]}

    def load_state(self, states: dict | Sequence[dict]) -> None:
        """Continue from :meth:`state`'s dicts, one per member (a single dict for one member)."""
        states = [states] if isinstance(states, dict) else list(states)
        self.learner.load_state([s["learner"] for s in states])
        for part in self.parts:
            part.source.load_state([states[k]["discriminator"] for k in part.members])
        self.last_discriminator = [s["last_discriminator"] for s in states]
