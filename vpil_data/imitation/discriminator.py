"""The discriminator network on (s, a) and its update step."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch.nn import functional as F

from vpil_data.errors import InputError
from vpil_data.imitation import objectives
from vpil_data.imitation.objectives import Objective
from vpil_data.imitation.sampling import SAMPLINGS, SourceSampler, check_sampling
from vpil_data.nn import ACTIVATIONS, NormalisedMLP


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
    """A discriminator, its optimiser, and the samples of every fixed source.

    Args:
        sources: the fixed data, ``{source: (n, obs_dim + act_dim)}`` (Γ+, Γ−, expert);
            the policy's samples arrive with each :meth:`update`.
        trajectories: ``{source: (n,)}``, the trajectory of every row (for ``episode``
            sampling).
        objective: which sources, labels and weights.
    """

    def __init__(self, sources: dict[str, np.ndarray], trajectories: dict[str, np.ndarray], objective: Objective,
                 config: DiscriminatorConfig, seed: int) -> None:
        config.validate()
        missing = [s for s in objective.sources if s != objectives.POLICY and s not in sources]
        if missing:
            raise InputError(f"objective {objective.name} needs data for {', '.join(missing)}")
        self.config, self.objective = config, objective
        self.sampling = config.sampling_for(objective)
        self.sources = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in sources.items()}
        self.samplers = {k: SourceSampler(trajectories[k], self.sampling) for k in sources}
        data = np.concatenate([v for v in sources.values()])
        in_dim = data.shape[1]
        mean, std = (data.mean(0), data.std(0) + 1e-6) if config.normalize else (np.zeros(in_dim), np.ones(in_dim))
        # Two private generators from ``seed``, none global: one for the initial parameters
        # (used only here), one for the minibatches (saved with the state).
        self.generator = torch.Generator().manual_seed(seed)
        self.network = Discriminator(in_dim, config, mean, std, torch.Generator().manual_seed(seed))
        self.optimiser = torch.optim.Adam(self.network.parameters(), lr=config.learning_rate)

    def update(self, policy_samples: np.ndarray, policy_weights: np.ndarray | None = None) -> dict[str, float]:
        """``updates`` minibatch steps; returns the last loss and the accuracy on its batch.

        ``policy_weights``: per row of ``policy_samples``, its weight under this
        discriminator's sampling (:func:`vpil_data.imitation.sampling.rollout_weights`);
        ``None`` draws them uniformly.
        """
        data = {**self.sources, objectives.POLICY: torch.as_tensor(policy_samples, dtype=torch.float32)}
        samplers = {**self.samplers, objectives.POLICY: SourceSampler.from_weights(policy_weights, len(policy_samples))}
        stats: dict[str, float] = {}
        for _ in range(self.config.updates):
            batches = {s: data[s][samplers[s].sample(self.config.batch_size, self.generator)]
                       for s in self.objective.sources}
            logits = {s: self.network(x) for s, x in batches.items()}
            loss = objectives.loss(self.objective, logits)
            if self.config.entropy_coef:
                z = torch.cat(list(logits.values()))
                entropy = (F.softplus(z) - z * torch.sigmoid(z)).mean()  # mean Bernoulli entropy of σ(z)
                loss = loss - self.config.entropy_coef * entropy
            if self.config.gradient_penalty:
                loss = loss + self.config.gradient_penalty * self._penalty(batches)
            self.optimiser.zero_grad(set_to_none=True)
            loss.backward()
            self.optimiser.step()
            with torch.no_grad():
                correct = [((logits[t.source] > 0).float() == t.label).float().mean() for t in self.objective.terms]
                stats = {"discriminator_loss": float(loss), "discriminator_accuracy": float(torch.stack(correct).mean())}
        return stats

    def _penalty(self, batches: dict[str, torch.Tensor]) -> torch.Tensor:
        real = torch.cat([batches[t.source] for t in self.objective.terms if t.label == 1.0])
        fake = batches[objectives.POLICY]
        real = real[torch.randint(len(real), (len(fake),), generator=self.generator)]
        mix = torch.rand(len(fake), 1, generator=self.generator)
        points = (mix * real + (1 - mix) * fake).requires_grad_(True)
        gradient, = torch.autograd.grad(self.network(points).sum(), points, create_graph=True)
        return (gradient.norm(dim=1) - 1).pow(2).mean()

    @torch.no_grad()
    def reward(self, samples: np.ndarray, kind: str) -> np.ndarray:
        """The policy's reward for each (s, a) row."""
        return objectives.REWARDS[kind](self.network(torch.as_tensor(samples, dtype=torch.float32))).numpy()

    def state(self) -> dict:
        return {"network": self.network.state_dict(), "optimiser": self.optimiser.state_dict(),
                "generator": self.generator.get_state()}

    def load_state(self, state: dict) -> None:
        self.network.load_state_dict(state["network"])
        self.optimiser.load_state_dict(state["optimiser"])
        self.generator.set_state(state["generator"])
