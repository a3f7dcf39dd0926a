"""Run whole episodes of a fixed policy on a vector of envs: evaluation and pool collection.

Episode ``i`` is started with ``seeds[i]``. Envs take the next pending episode as they
finish one, so every episode runs on its own seed whatever the order they end in; with
the same seeds and action seed the same episodes come out, in the same order.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from typing import Callable, Iterator, Sequence

import numpy as np
import torch

from vpil_data.envs.spec import EnvSpec
from vpil_data.formats.episode import Episode
from vpil_data.nn import threads
from vpil_data.rl.policy import Actor
from vpil_data.rl.vec_env import NO_SEED, VecEnv


@dataclass
class EpisodeRecord:
    """One finished episode; the step arrays are present only when recording."""

    index: int  # position in ``seeds``
    seed: int
    total_return: float
    length: int
    terminated: bool
    observations: np.ndarray | None = None  # (T + 1, obs_dim)
    actions: np.ndarray | None = None  # (T, act_dim), clipped as the env executed them
    rewards: np.ndarray | None = None
    terminations: np.ndarray | None = None
    truncations: np.ndarray | None = None

    def as_episode(self, episode_id: int, tier: str, demonstrator: str) -> Episode:
        """The recorded steps as the :class:`Episode` every trajectory format writes."""
        if self.actions is None:
            raise ValueError("the episode was run without record=True")
        return Episode(episode_id, self.seed, tier, demonstrator, self.observations, self.actions, self.rewards,
                       self.terminations, self.truncations)


def run_episodes(
    policy: Actor,
    spec: EnvSpec,
    seeds: Sequence[int],
    *,
    deterministic: bool = False,
    action_seed: int = 0,
    record: bool = False,
    n_envs: int = 8,
    n_workers: int | None = None,
    envs: VecEnv | None = None,
    on_step: Callable[[int], None] | None = None,
) -> Iterator[EpisodeRecord]:
    """Yield one :class:`EpisodeRecord` per seed, in the order the episodes finish.

    Args:
        policy: acts on raw observations (its normaliser is inside it).
        seeds: one env reset seed per episode.
        deterministic: use the mean action instead of sampling.
        action_seed: seed of the action noise.
        record: keep observations, actions, rewards and flags of every step.
        n_envs, n_workers: vectorisation (see :class:`VecEnv`).
        envs: an open :class:`VecEnv` of ``spec`` to reuse (then ``n_envs`` and
            ``n_workers`` are its own); without it one is opened and closed here.
        on_step: called with the number of env steps taken in each vector step.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        return
    n_envs = envs.n_envs if envs is not None else min(n_envs, len(seeds))
    generator = torch.Generator().manual_seed(action_seed)
    running = [i if i < len(seeds) else -1 for i in range(n_envs)]  # each env's episode index; -1: idle
    pending = list(range(n_envs, len(seeds)))
    with nullcontext(envs) if envs is not None else VecEnv(spec, n_envs, n_workers) as envs, threads(1):
        obs = envs.reset([seeds[i] if i >= 0 else NO_SEED for i in running])
        buffers = [_Buffer(o) for o in obs] if record else []
        returns, lengths = np.zeros(n_envs), np.zeros(n_envs, dtype=int)
        while any(index >= 0 for index in running):
            actions = policy.act(obs, deterministic=deterministic, generator=generator)
            # Each env is offered a pending episode before the step; the envs that finish
            # take theirs, the others' offers stay pending.
            offers = pending[:n_envs] + [-1] * max(0, n_envs - len(pending))
            active = np.asarray(running) >= 0
            result = envs.step(actions, [seeds[o] if o >= 0 else NO_SEED for o in offers], active)
            returns += result.rewards
            lengths += 1
            if on_step:
                on_step(int(active.sum()))
            taken = []
            for i in range(n_envs):
                if running[i] >= 0 and record:
                    buffers[i].add(np.clip(actions[i], envs.action_low, envs.action_high), result, i)
                if not active[i] or not result.done[i]:
                    continue
                if running[i] >= 0:
                    index = running[i]
                    episode = EpisodeRecord(index, seeds[index], float(returns[i]), int(lengths[i]), bool(result.terminated[i]))
                    if record:
                        buffers[i].finish(episode)
                    yield episode
                running[i] = offers[i]
                if offers[i] >= 0:
                    taken.append(offers[i])
                returns[i], lengths[i] = 0.0, 0
                if record:
                    buffers[i] = _Buffer(result.obs[i])
            pending = [p for p in pending if p not in taken]
            obs = result.obs


class _Buffer:
    """The steps of one running episode."""

    def __init__(self, first_obs: np.ndarray) -> None:
        self.observations = [first_obs]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminations: list[bool] = []
        self.truncations: list[bool] = []

    def add(self, action: np.ndarray, result, i: int) -> None:
        self.actions.append(action)
        self.rewards.append(result.rewards[i])
        self.terminations.append(bool(result.terminated[i]))
        self.truncations.append(bool(result.truncated[i]))
        self.observations.append(result.final_obs[i] if result.done[i] else result.obs[i])

    def finish(self, episode: EpisodeRecord) -> None:
        episode.observations = np.asarray(self.observations, dtype=np.float64)
        episode.actions = np.asarray(self.actions, dtype=np.float32)
        episode.rewards = np.asarray(self.rewards, dtype=np.float64)
        episode.terminations = np.asarray(self.terminations, dtype=bool)
        episode.truncations = np.asarray(self.truncations, dtype=bool)


def evaluate(policy: Actor, spec: EnvSpec, seeds: Sequence[int], **kwargs) -> tuple[np.ndarray, np.ndarray]:
    """Returns and lengths of one episode per seed, in seed order; keyword arguments as :func:`run_episodes`."""
    returns, lengths = np.zeros(len(seeds)), np.zeros(len(seeds), dtype=int)
    for episode in run_episodes(policy, spec, seeds, **kwargs):
        returns[episode.index], lengths[episode.index] = episode.total_return, episode.length
    return returns, lengths
