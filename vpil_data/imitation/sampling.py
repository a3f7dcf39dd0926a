"""How the discriminator draws its samples from each source: the unit its occupancy counts.

Theorem 2 counts *trajectories*: Γ+ holds a fraction 2α − α² of expert trajectories, Γ−
a fraction α². A discriminator that draws transitions uniformly from a source weighs every
trajectory by its length instead; on Hopper the expert's episodes run 1,000 steps and the
non-experts' far fewer, so per transition Γ+ is much more than 2α − α² expert and eq. 8's
fixed point with the α that COMPILER is given is no longer p_E. Two samplings:

- ``episode``: every trajectory of a source weighs the same (pick one uniformly, then one
  of its transitions uniformly): the source's occupancy is the mean of its trajectories'
  own occupancies, the mixture that Theorem 2 speaks of. COMPILER's and COMPILER-E's
  default (each objective names its own, :attr:`Objective.sampling`), and applied to the policy's own samples too (:func:`rollout_weights`).
- ``transition``: every transition weighs the same (uniform over rows): the occupancy of
  the pooled transitions, what GAIL implementations and the reference code use. GAIL's
  default: it imitates Γ+ as given, and per transition Γ+ holds more expert data on
  Hopper, so this is the stronger baseline there.
"""

from __future__ import annotations

import numpy as np
import torch

from vpil_data.errors import InputError

SAMPLINGS = ("episode", "transition")

def check_sampling(sampling: str) -> None:
    if sampling not in SAMPLINGS:
        raise InputError(f"unknown discriminator sampling {sampling!r}: use {' or '.join(SAMPLINGS)}")


class SourceSampler:
    """Draws row indices of one source, each row with a fixed probability.

    Args:
        trajectories: per row, the id of its trajectory (rows of one trajectory share it).
        sampling: ``episode`` (every trajectory weighs the same) or ``transition`` (every
            row the same, drawn with ``torch.randint`` exactly as the discriminator always
            has, so ``transition`` reproduces earlier runs).
    """

    def __init__(self, trajectories: np.ndarray, sampling: str) -> None:
        check_sampling(sampling)
        trajectories = np.asarray(trajectories)
        if len(trajectories) < 1:
            raise InputError("a discriminator source needs at least one transition")
        self.rows, self.weights = len(trajectories), None
        if sampling == "episode":
            _, inverse, lengths = np.unique(trajectories, return_inverse=True, return_counts=True)
            self._set_weights(1.0 / lengths[inverse])  # each trajectory's rows sum to one

    @classmethod
    def from_weights(cls, weights: np.ndarray | None, rows: int) -> "SourceSampler":
        """A sampler drawing row i with probability ``weights[i] / sum(weights)`` (uniform if None)."""
        sampler = cls(np.arange(rows), "transition")
        if weights is not None:
            sampler._set_weights(weights)
        return sampler

    def _set_weights(self, weights: np.ndarray) -> None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (self.rows,) or not np.isfinite(weights).all() or (weights < 0).any() or weights.sum() <= 0:
            raise InputError("sampling weights must be one per row, finite, non-negative and not all zero")
        self.weights = torch.as_tensor(weights / weights.sum())

    def probabilities(self) -> np.ndarray:
        """The exact probability with which :meth:`sample` draws each row."""
        if self.weights is None:
            return np.full(self.rows, 1.0 / self.rows)
        return self.weights.numpy().copy()

    def sample(self, count: int, generator: torch.Generator) -> torch.Tensor:
        """``count`` row indices, drawn independently (with replacement)."""
        if self.weights is None:
            return torch.randint(self.rows, (count,), generator=generator)
        return torch.multinomial(self.weights, count, replacement=True, generator=generator)


def rollout_weights(dones: np.ndarray, start_lengths: np.ndarray, typical_length: float | None,
                    sampling: str) -> np.ndarray | None:
    """Per-row weights that make a rollout's transitions count the way ``sampling`` says.

    ``episode``: a transition of an episode of T steps weighs 1/T, so every episode of the
    policy counts once, as the demonstrations' trajectories do. A rollout holds pieces of
    episodes: the first piece of each env continues an episode that began ``start_lengths``
    steps before the rollout (its T counts them), and the last piece is still running, so
    its T is unknown: it is taken as the larger of its length so far and
    ``typical_length`` (the mean length of the policy's recent finished episodes, or its
    length so far when there is none).

    Args:
        dones: (n_steps, n_envs), 1 where an episode ended after the step.
        start_lengths: (n_envs,) steps each env's running episode had before the rollout.
        typical_length: mean length of recently finished episodes, or None.
        sampling: ``episode`` or ``transition``.

    Returns:
        (n_steps * n_envs,) weights in the rollout's time-major row order, or ``None`` for
        ``transition`` (uniform).
    """
    check_sampling(sampling)
    if sampling == "transition":
        return None
    n_steps, n_envs = dones.shape
    lengths = np.empty((n_steps, n_envs))
    for env in range(n_envs):
        ends = np.flatnonzero(dones[:, env] > 0)
        begin, before = 0, int(start_lengths[env])
        for end in ends:
            lengths[begin:end + 1, env] = before + end + 1 - begin
            begin, before = end + 1, 0
        if begin < n_steps:  # still running when the rollout stopped
            so_far = before + n_steps - begin
            lengths[begin:, env] = max(so_far, typical_length or so_far)
    return (1.0 / lengths).reshape(-1)
