"""One recorded episode, the unit every trajectory format reads and writes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    """An episode as Minari lays it out: ``T`` steps and ``T + 1`` observations.

    ``observations[t]`` is the state in which ``actions[t]`` was taken, so
    ``(observations[t], actions[t])`` for ``t < T`` are the aligned state-action pairs of
    the occupancy measure; ``observations[T]`` is the last observation.

    Attributes:
        episode_id: index of the episode in its pool (``episode_{id}`` in HDF5).
        seed: the seed its env was reset with.
        tier: the demonstrator tier that acted (``expert``, ``non-expert-1``, ...).
        demonstrator: the checkpoint that acted (e.g. ``step-81920``).
        observations: (T + 1, obs_dim) float64, raw (unnormalised) env observations.
        actions: (T, act_dim) float32, the actions the env executed (clipped to its bounds).
        rewards: (T,) float64.
        terminations, truncations: (T,) bool; at most the last entry of either is true.
    """

    episode_id: int
    seed: int
    tier: str
    demonstrator: str
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def total_return(self) -> float:
        return float(self.rewards.sum())


def state_action(observations: np.ndarray, actions: np.ndarray, action_low: np.ndarray | None = None,
                 action_high: np.ndarray | None = None) -> np.ndarray:
    """The (s, a) feature rows of the occupancy measure: concat(s, a) as float64.

    Pools hold actions as the env executed them (clipped to its bounds); a policy's sampled
    actions are not, so pass the env's bounds for those and they are clipped the same way.
    """
    if action_low is not None:
        actions = np.clip(actions, action_low, action_high)
    return np.concatenate([observations, actions.astype(np.float64)], axis=1)
