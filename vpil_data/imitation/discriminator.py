"""The discriminator network on (s, a) and its update step."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch.nn import functional as F

from vpil_data.errors import InputError
from vpil_data.formats.episode import state_action
from vpil_data.imitation import objectives
from vpil_data.imitation.method import Batch, Online
from vpil_data.imitation.objectives import Objective
from vpil_data.imitation.sampling import SAMPLINGS, SourceSampler, check_sampling
from vpil_data.kinds import Transitions
from vpil_data.nn import (ACTIVATIONS, Adam, NormalisedMLP, StackedNormalisedMLP, member_optimiser_state,
                           member_state, stack_optimiser_states)
from vpil_data.rl.ppo import PPO, Rollout


@dataclass(frozen=True)
class DiscriminatorConfig:
    """Settings of the discriminator.

    Attributes:
        hidden: hidden layer sizes (the reference code uses 500-500 tanh).
        activation: ``tanh`` or ``relu``.
        learning_rate: the discriminator's Adam step size.
        batch_size: samples drawn from *each* source per update.
        updates: minibatch updates per discriminator round.
        normalize: standardise inputs with the demonstration data's mean and std (the
            reference feeds raw inputs).
        gradient_penalty: weight of (‖∇z‖ − 1)² at points between demonstration and policy
            samples (Gulrajani et al. 2017, as DAC uses it for GAIL); 0 turns it off.
        entropy_coef: bonus on the entropy of σ(z), keeping it from saturating (the
            reference code and OpenAI baselines' GAIL use 1e-3).
        sampling: how each source's samples are drawn, the policy's included: ``episode``
            (every trajectory weighs the same: Theorem 2's occupancy) or ``transition``
            (every transition the same); ``None`` takes the objective's own
            (:attr:`Objective.sampling`).
    """

    hidden: tuple[int, ...] = (100, 100)
    activation: str = "tanh"
    learning_rate: float = 3e-4
    batch_size: int = 256
    updates: int = 8
    normalize: bool = True
    gradient_penalty: float = 0.0
    entropy_coef: float = 1e-3
    sampling: str | None = field(default=None, metadata={"choices": SAMPLINGS})

    def sampling_for(self, objective: Objective) -> str:
        """The sampling this config gives ``objective``: its own, or the objective's default."""
        return self.sampling or objective.sampling

    def validate(self) -> None:
        if self.sampling is not None:
            check_sampling(self.sampling)
        if self.activation not in ("tanh", "relu"):
            raise InputError(f"unknown discriminator activation {self.activation!r}: use tanh or relu")
        if not self.hidden or min(self.hidden) < 1 or self.batch_size < 1 or self.updates < 0:
            raise InputError("the discriminator needs positive layer sizes and batch size, and updates >= 0")
        if not all(math.isfinite(v) for v in (self.learning_rate, self.gradient_penalty, self.entropy_coef)):
            raise InputError("the discriminator's learning rate, gradient penalty and entropy weight must be finite "
                             f"numbers, got {self.learning_rate}, {self.gradient_penalty}, {self.entropy_coef}")
        if self.gradient_penalty < 0 or self.entropy_coef < 0 or self.learning_rate <= 0:
            raise InputError("discriminator learning rate must be positive, penalty and entropy weights non-negative")


class Discriminator(NormalisedMLP):
    """z(s, a): the logit that (s, a) comes from the demonstration side.

    The shared :class:`~vpil_data.nn.NormalisedMLP` shaped by a :class:`DiscriminatorConfig`;
    its state_dict keys (``body.N.*``, ``mean``, ``std``) are those of saved checkpoints.

    Args:
        in_dim: width of the concatenated (s, a).
        config: hidden sizes and activation.
        mean, std: input statistics.
        generator: where the initial parameters come from (``None``: torch's global one).
    """

    def __init__(self, in_dim: int, config: DiscriminatorConfig, mean: np.ndarray, std: np.ndarray,
                 generator: torch.Generator | None = None) -> None:
        super().__init__(in_dim, config.hidden, ACTIVATIONS[config.activation], mean, std, generator)


class DiscriminatorTrainer:
    """K discriminators (one per seed), their optimiser, and the samples of every fixed source.

    The members share the fixed data and its input statistics; each draws its minibatches
    from its own generator and has its own parameters and moments, stacked so that one
    batched op updates all K (:class:`~vpil_data.nn.StackedNormalisedMLP`).

    Args:
        sources: the fixed data, ``{source: (n, obs_dim + act_dim)}`` (Γ+, Γ−, expert);
            the policies' samples arrive with each :meth:`update`.
        trajectories: ``{source: (n,)}``, the trajectory of every row (for ``episode``
            sampling).
        objective: which sources, labels and weights; one per member, or one for all (the
            members' objectives may differ in their weights only).
        seeds: one per member.
    """

    def __init__(self, sources: dict[str, np.ndarray], trajectories: dict[str, np.ndarray],
                 objective: Objective | Sequence[Objective], config: DiscriminatorConfig, seeds: int | Sequence[int]) -> None:
        config.validate()
        self.seeds = [int(seeds)] if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
        members = [objective] * len(self.seeds) if isinstance(objective, Objective) else list(objective)
        objective = members[0]
        if len(members) != len(self.seeds) or any(
                [(t.source, t.label) for t in o.terms] != [(t.source, t.label) for t in objective.terms] for o in members):
            raise InputError("stacked discriminators need one objective per seed, all with the same terms")
        # each member's own term weights (COMPILER-E seeds' α̂ differ); the terms themselves are shared
        self.term_weights = torch.tensor([[t.weight for t in o.terms] for o in members])
        missing = [s for s in objective.sources if s != objectives.POLICY and s not in sources]
        if missing:
            raise InputError(f"objective {objective.name} needs data for {', '.join(missing)}")
        self.config, self.objective = config, objective
        self.sampling = config.sampling_for(objective)
        self.sources = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in sources.items()}
        self.samplers = {k: SourceSampler(trajectories[k], self.sampling) for k in sources}
        data = np.concatenate([v for v in sources.values()])
        # Two private generators per seed, none global: one for the initial parameters
        # (used only here), one for the minibatches (saved with the state).
        self.generators = [torch.Generator().manual_seed(seed) for seed in self.seeds]
        self.network = self._network(data, [torch.Generator().manual_seed(seed) for seed in self.seeds])
        self.optimiser = Adam(self.network.parameters(), lr=config.learning_rate)
        self._members = torch.arange(len(self.seeds))[:, None]

    def _network(self, data: np.ndarray, generators: list[torch.Generator]) -> torch.nn.Module:
        """The K stacked networks, each member's initial parameters from its generator."""
        in_dim = data.shape[1]
        mean, std = (data.mean(0), data.std(0) + 1e-6) if self.config.normalize else (np.zeros(in_dim), np.ones(in_dim))
        return StackedNormalisedMLP([Discriminator(in_dim, self.config, mean, std, g) for g in generators])

    def _logits(self, source: str, rows: torch.Tensor) -> torch.Tensor:
        """(K, n) logits of each member on its (K, n, dim) rows of ``source``."""
        return self.network(rows)

    def _draw(self, sampler: SourceSampler, count: int) -> torch.Tensor:
        """(K, count) row indices, member k's from its own generator."""
        return torch.stack([sampler.sample(count, generator) for generator in self.generators])

    def update(self, policy_samples: np.ndarray, policy_weights: Sequence[np.ndarray | None] | None = None
               ) -> list[dict[str, float]]:
        """``updates`` minibatch steps of every member; returns each one's last loss and the
        accuracy on its batch.

        ``policy_samples``: (K, n, dim), member k's policy's rows. ``policy_weights``: per
        member, each row's weight under this discriminator's sampling
        (:func:`vpil_data.imitation.sampling.rollout_weights`); ``None`` draws uniformly.
        """
        policy = torch.as_tensor(policy_samples, dtype=torch.float32)
        weights = policy_weights if policy_weights is not None else [None] * len(self.seeds)
        policy_samplers = [SourceSampler.from_weights(w, policy.shape[1]) for w in weights]
        stats: list[dict[str, float]] = []
        for _ in range(self.config.updates):
            batches, drawn = {}, {}
            for source in self.objective.sources:  # each generator draws the sources in this order
                if source == objectives.POLICY:
                    rows = torch.stack([sampler.sample(self.config.batch_size, generator)
                                        for sampler, generator in zip(policy_samplers, self.generators)])
                    batches[source] = policy[self._members, rows]
                else:
                    drawn[source] = self._draw(self.samplers[source], self.config.batch_size)
                    batches[source] = self.sources[source][drawn[source]]
            logits = {s: self._logits(s, x) for s, x in batches.items()}
            loss = self._loss(logits, batches, self._row_weights(drawn))
            self.optimiser.zero_grad(set_to_none=True)
            loss.sum().backward()  # the members share no parameter: each gets its own gradient
            self.optimiser.step()
            self._after_step(batches, drawn)
            with torch.no_grad():
                correct = torch.stack([((logits[t.source] > 0).float() == t.label).float().mean(-1)
                                       for t in self.objective.terms]).mean(0)
                stats = [{"discriminator_loss": l, "discriminator_accuracy": a}
                         for l, a in zip(loss.tolist(), correct.tolist())]
        return stats

    def _loss(self, logits: dict[str, torch.Tensor], batches: dict[str, torch.Tensor],
              weights: dict[str, torch.Tensor] | None) -> torch.Tensor:
        """(K,) the members' losses on their batches: the objective, its entropy bonus and penalty."""
        loss = objectives.loss(self.objective, logits, weights, term_weights=self.term_weights)
        if self.config.entropy_coef:
            z = torch.cat(list(logits.values()), dim=-1)
            entropy = (F.softplus(z) - z * torch.sigmoid(z)).mean(-1)  # mean Bernoulli entropy of σ(z)
            loss = loss - self.config.entropy_coef * entropy
        if self.config.gradient_penalty:
            loss = loss + self.config.gradient_penalty * self._penalty(batches)
        return loss

    def _row_weights(self, drawn: dict[str, torch.Tensor]) -> dict[str, torch.Tensor] | None:
        """Per-row weights of the drawn source rows in the loss (None: every row the same)."""
        return None

    def _after_step(self, batches: dict[str, torch.Tensor], drawn: dict[str, torch.Tensor]) -> None:
        """What a subclass does after each discriminator step (CAIL updates its confidence)."""

    def summary(self, k: int) -> dict[str, object]:
        """What member ``k``'s artifact records of this discriminator beyond its losses (none)."""
        return {}

    def _penalty(self, batches: dict[str, torch.Tensor]) -> torch.Tensor:
        real = torch.cat([batches[t.source] for t in self.objective.terms if t.label == 1.0], dim=1)
        fake = batches[objectives.POLICY]
        count = fake.shape[1]
        real = real[self._members, torch.stack([torch.randint(real.shape[1], (count,), generator=g) for g in self.generators])]
        mix = torch.stack([torch.rand(count, 1, generator=g) for g in self.generators])
        points = (mix * real + (1 - mix) * fake).requires_grad_(True)
        gradient, = torch.autograd.grad(self.network(points).sum(), points, create_graph=True)
        return (gradient.norm(dim=-1) - 1).pow(2).mean(-1)

    def policy_samples(self, rollout: Rollout, learner: PPO) -> np.ndarray:
        """(K, n_steps * n_envs, obs + act): each member's concat(s, a), the action as the env ran it."""
        return policy_state_actions(rollout, learner)

    def record(self, k: int) -> dict | None:
        """A GAIL discriminator is not kept in the artifact."""
        return None

    @torch.no_grad()
    def reward(self, samples: np.ndarray, kind: str) -> np.ndarray:
        """(K, n): each member's policy reward for its (K, n, dim) rows."""
        return objectives.REWARDS[kind](self._logits(objectives.POLICY, torch.as_tensor(samples, dtype=torch.float32))).numpy()

    def state(self, k: int = 0) -> dict:
        """Member ``k``'s network, moments and generator: the dict a solo trainer of its seed saves."""
        return {"network": member_state(self.network, k), "optimiser": member_optimiser_state(self.optimiser, k),
                "generator": self.generators[k].get_state()}

    def load_state(self, states: dict | Sequence[dict]) -> None:
        """Continue from :meth:`state`'s dicts, one per member (a single dict for one)."""
        states = [states] if isinstance(states, dict) else list(states)
        with torch.no_grad():
            for key, value in self.network.state_dict().items():
                for k, state in enumerate(states):
                    value[k].copy_(state["network"][key])
        self.optimiser.load_state_dict(stack_optimiser_states([s["optimiser"] for s in states]))
        for generator, state in zip(self.generators, states):
            generator.set_state(state["generator"])


def clipped_actions(rollout: Rollout, learner: PPO) -> tuple[np.ndarray, np.ndarray]:
    """The rollout's (K, n, ·) observations and actions, each action clipped to the env's bounds as it ran."""
    observations, actions = rollout.transitions()
    return observations, np.clip(actions, learner.info.action_low, learner.info.action_high)


def policy_state_actions(rollout: Rollout, learner: PPO) -> np.ndarray:
    """(K, n_steps * n_envs, obs + act) concat(s, a) rows of each member's rollout."""
    observations, clipped = clipped_actions(rollout, learner)
    return state_action(observations.reshape(-1, observations.shape[-1]), clipped.reshape(-1, clipped.shape[-1])
                        ).reshape(*observations.shape[:2], -1)


def demonstration_record(config: DiscriminatorConfig, objective: Objective, trajectories: dict[str, np.ndarray]
                         ) -> dict[str, object]:
    """What a policy artifact records of its discriminator's data: the sampling and each source's trajectories."""
    return {"discriminator_sampling": config.sampling_for(objective),
            "demonstration_trajectories": {key: int(len(np.unique(v))) for key, v in trajectories.items()}}


def on_demonstrations(demonstrations: Callable[[Batch], dict[str, Transitions]]) -> Callable[[Batch], Online]:
    """The build of a GAIL-form method (GAIL, GAIL_expert, COMPILER, COMPILER-E): a discriminator
    on (s, a) rows of the demonstrations ``demonstrations`` picks, under the batch's objectives."""

    def build(batch: Batch) -> Online:
        chosen = demonstrations(batch)
        trajectories = {key: v.trajectories for key, v in chosen.items()}
        discriminator = DiscriminatorTrainer({key: v.features() for key, v in chosen.items()}, trajectories,
                                             batch.objectives, batch.config.adversarial.discriminator,
                                             [seed + 1 for seed in batch.learner.seeds])
        record = demonstration_record(batch.config.adversarial.discriminator, batch.objectives[0], trajectories)
        return Online(discriminator, batch.objectives[0].reward, [record] * len(batch.configs))

    return build
