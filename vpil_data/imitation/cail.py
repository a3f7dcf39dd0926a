"""CAIL: confidence-aware imitation learning (Zhang, Cao, Sadigh & Sui, NeurIPS 2021).

CAIL imitates demonstrations of varying optimality, each weighted by a confidence β in
[0, 1] that it learns together with the policy (its Algorithm 1):

- inner level: AIRL (:mod:`vpil_data.imitation.airl`) on every demonstration, the
  demonstration term of the discriminator's loss weighted by β;
- outer level: β descends the ranking loss of the reward after one look-ahead step of the
  inner loss, θ' = θ − μ ∇_θ L_in(θ, β), on a few demonstrations whose quality is labelled:
  for labelled τ_i better than τ_j, −log σ(R_θ'(τ_i) − R_θ'(τ_j)) with R the sum of f over
  the trajectory (CAIL's eq. 7-8, with T-REX's loss as the ranking loss).

As the vague-feedback paper runs it: the demonstrations are Γ+ and Γ− together, and 5 %
of their trajectories carry their true quality (the episode's env return), drawn by the
seed; CAIL reads nothing else of the ground truth.

Departures: one confidence per trajectory, not per (s, a) (the labels are per trajectory,
and a trajectory's steps share its demonstrator); β starts at 1 (every demonstration
trusted, plain AIRL) and takes Adam steps, clipped to [0, 1], after each discriminator
step; μ is the discriminator's learning rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
from torch.func import functional_call

from vpil_data.errors import InputError
from vpil_data.imitation import objectives
from vpil_data.imitation.airl import AIRLDiscriminator, discriminator_sources, follow_learner
from vpil_data.imitation.discriminator import DiscriminatorConfig
from vpil_data.imitation.method import Batch, MethodData, Online
from vpil_data.imitation.objectives import Objective
from vpil_data.kinds import Transitions
from vpil_data.imitation.preferences import bradley_terry_loss
from vpil_data.nn import Adam, member_optimiser_state, stack_optimiser_states


@dataclass(frozen=True)
class CAILConfig:
    """Settings of CAIL beyond AIRL's.

    Attributes:
        labelled_fraction: share of the trajectories whose true quality CAIL is given
            (the vague-feedback paper's 5 %; at least two are labelled).
        confidence_learning_rate: Adam's step size for the confidences.
    """

    labelled_fraction: float = 0.05
    confidence_learning_rate: float = 1e-2

    def validate(self) -> None:
        if not 0 < self.labelled_fraction <= 1 or self.confidence_learning_rate <= 0:
            raise InputError("CAIL needs labelled_fraction in (0, 1] and a positive confidence learning rate")


class CAILDiscriminator(AIRLDiscriminator):
    """K AIRL discriminators whose demonstrations are weighted by learned confidences.

    Args:
        sources: ``{demonstrations: airl.demonstration_rows(...)}`` of Γ+ and Γ− together.
        trajectories: per source, each row's trajectory id.
        labelled: per member (seed), trajectory id -> its true quality, for its labelled few.
        confidence_learning_rate: Adam's step for β.
        The others: as :class:`AIRLDiscriminator`.
    """

    def __init__(self, sources: dict[str, np.ndarray], trajectories: dict[str, np.ndarray],
                 objective: Objective | Sequence[Objective], config: DiscriminatorConfig, seeds: int | Sequence[int],
                 obs_dim: int, act_dim: int, gamma: float, state_only: bool, labelled: Sequence[dict[int, float]],
                 confidence_learning_rate: float) -> None:
        super().__init__(sources, trajectories, objective, config, seeds, obs_dim, act_dim, gamma, state_only)
        ids, inverse = np.unique(trajectories[objectives.DEMONSTRATIONS], return_inverse=True)
        self.trajectory_ids = ids
        self.row_trajectory = torch.as_tensor(inverse)
        self.confidence = torch.nn.Parameter(torch.ones(len(self.seeds), len(ids)))
        self.confidence_optimiser = Adam([self.confidence], lr=confidence_learning_rate)
        if len(labelled) != len(self.seeds):
            raise InputError(f"CAIL needs one set of labels per seed: {len(labelled)} for {len(self.seeds)} seeds")
        self._set_labels(self.sources[objectives.DEMONSTRATIONS], trajectories[objectives.DEMONSTRATIONS], labelled)

    def _set_labels(self, rows: torch.Tensor, of_row: np.ndarray, labelled: Sequence[dict[int, float]]) -> None:
        """Each member's labelled rows, which labelled trajectory each row is of, and its
        (better, worse) pairs, padded to one shape: pad rows count in a spare slot, pad pairs
        are masked out.

        The shape is fixed by the data and the label count alone (rows: the count times the
        longest trajectory; pairs: every pair of the count), never by the other members'
        labels: a member's sums then run over the same lengths whoever trains beside it, so
        a seed's confidences are the same alone or among others, bit for bit."""
        self.labelled = [sorted(mine) for mine in labelled]
        slots = max(len(mine) for mine in self.labelled)
        chosen = [np.flatnonzero(np.isin(of_row, mine)) for mine in self.labelled]
        width = slots * int(np.unique(of_row, return_counts=True)[1].max())
        self.labelled_rows = torch.zeros(len(self.seeds), width, rows.shape[1])
        self.labelled_index = torch.full((len(self.seeds), width), slots, dtype=torch.long)
        pairs = [[(i, j) for i, a in enumerate(mine) for j, b in enumerate(mine) if quality[a] > quality[b]]
                 for mine, quality in zip(self.labelled, labelled)]  # (better, worse), every pair of two qualities
        count = max(1, slots * (slots - 1) // 2)
        self.pairs = torch.zeros(len(self.seeds), count, 2, dtype=torch.long)
        self.pair_mask = torch.zeros(len(self.seeds), count)
        for k, (mine, rows_k, pairs_k) in enumerate(zip(self.labelled, chosen, pairs)):
            self.labelled_rows[k, :len(rows_k)] = rows[rows_k]
            self.labelled_index[k, :len(rows_k)] = torch.as_tensor(np.searchsorted(mine, of_row[rows_k]))
            if pairs_k:
                self.pairs[k, :len(pairs_k)] = torch.tensor(pairs_k)
                self.pair_mask[k, :len(pairs_k)] = 1.0
        self.slots = slots

    def _weights(self, drawn: dict[str, torch.Tensor], confidence: torch.Tensor) -> dict[str, torch.Tensor]:
        beta = confidence.clamp(0, 1)[self._members, self.row_trajectory[drawn[objectives.DEMONSTRATIONS]]]
        ones = torch.ones(len(self.seeds), self.config.batch_size)
        return {objectives.DEMONSTRATIONS: beta + 1e-6, objectives.POLICY: ones}  # + ε: a batch of β = 0 stays defined

    def _row_weights(self, drawn: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self._weights(drawn, self.confidence.detach())

    def _after_step(self, batches: dict[str, torch.Tensor], drawn: dict[str, torch.Tensor]) -> None:
        """β's step: the ranking loss of f after a look-ahead step of the β-weighted inner loss."""
        if not self.pair_mask.any():
            return  # no seed's labels hold two qualities: nothing ranks the confidences
        buffers = dict(self.network.named_buffers())
        params = {name: p.detach().requires_grad_(True) for name, p in self.network.named_parameters()}
        network = lambda given: lambda rows: functional_call(self.network, {**given, **buffers}, (rows,))  # noqa: E731
        logits = {s: self._logits(s, x, network(params)) for s, x in batches.items()}
        inner = self._loss(logits, batches, self._weights(drawn, self.confidence)).sum()
        grads = torch.autograd.grad(inner, list(params.values()), create_graph=True)
        ahead = {name: p - self.config.learning_rate * g for (name, p), g in zip(params.items(), grads)}
        f = network(ahead)(self.labelled_rows)  # (K, labelled rows)
        returns = torch.zeros(len(self.seeds), self.slots + 1).scatter_add(1, self.labelled_index, f)
        better, worse = returns.gather(1, self.pairs[..., 0]), returns.gather(1, self.pairs[..., 1])
        outer = (bradley_terry_loss(worse, better) * self.pair_mask).sum(-1) / self.pair_mask.sum(-1).clamp(min=1)
        self.confidence_optimiser.zero_grad()
        self.confidence.grad, = torch.autograd.grad(outer.sum(), [self.confidence])
        self.confidence_optimiser.step()
        with torch.no_grad():
            self.confidence.clamp_(0, 1)

    def summary(self, k: int) -> dict[str, object]:
        """Seed ``k``'s confidences, by trajectory id, and the labels they were ranked by."""
        return {"confidence": dict(zip(map(str, self.trajectory_ids.tolist()), self.confidence[k].tolist())),
                "labelled_trajectories": [int(t) for t in self.labelled[k]]}

    def state(self, k: int = 0) -> dict:
        return {**super().state(k), "confidence": self.confidence[k].detach().clone(),
                "confidence_optimiser": member_optimiser_state(self.confidence_optimiser, k)}

    def load_state(self, states: dict | Sequence[dict]) -> None:
        states = [states] if isinstance(states, dict) else list(states)
        super().load_state(states)
        with torch.no_grad():
            self.confidence.copy_(torch.stack([s["confidence"] for s in states]))
        self.confidence_optimiser.load_state_dict(stack_optimiser_states([s["confidence_optimiser"] for s in states]))


def both_sides(data: MethodData) -> Transitions:
    """Γ+ and Γ− as one set of demonstrations: Γ−'s trajectories numbered after Γ+'s."""
    plus, minus = data.plus, data.minus
    offset = data.plus_count
    return Transitions(np.concatenate([plus.observations, minus.observations]),
                       np.concatenate([plus.actions, minus.actions]),
                       np.concatenate([plus.episode_ids, minus.episode_ids]), np.concatenate([plus.steps, minus.steps]),
                       np.concatenate([plus.trajectories, minus.trajectories + offset]))


def labels(data: MethodData, fraction: float, seed: int) -> dict[int, float]:
    """CAIL's labels: ``fraction`` of the Γ+ and Γ− trajectories (at least two), drawn by
    ``seed``, each with its episode's true return. The only ground truth CAIL reads: the
    pool's table is consulted for the drawn episodes alone.

    Returns:
        trajectory number (Γ+'s first, then Γ−'s, as :func:`both_sides` numbers them) -> return.
    """
    episodes = data.gamma.plus_episodes + data.gamma.minus_episodes
    count = min(len(episodes), max(2, round(fraction * len(episodes))))
    drawn = sorted(np.random.default_rng([seed, 0xCA11]).choice(len(episodes), count, replace=False).tolist())
    returns = data.episode_returns([episodes[t] for t in drawn])
    return {t: returns[episodes[t]] for t in drawn}


def build(batch: Batch) -> Online:
    """CAIL on Γ+ and Γ− together, each member with its own labelled few."""
    config, learner = batch.config, batch.learner
    sources, trajectories = discriminator_sources({objectives.DEMONSTRATIONS: both_sides(batch.data)})
    labelled = [labels(batch.data, c.cail.labelled_fraction, c.seed) for c in batch.configs]
    discriminator = CAILDiscriminator(sources, trajectories, batch.objectives, config.adversarial.discriminator,
                                      [seed + 1 for seed in learner.seeds], batch.info.obs_dim, batch.info.act_dim,
                                      config.adversarial.ppo.gamma, config.airl.state_only, labelled,
                                      config.cail.confidence_learning_rate)
    return follow_learner(discriminator, batch, trajectories)
