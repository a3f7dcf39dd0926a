"""SSRR: self-supervised reward regression (Chen, Paleja & Gombolay, CoRL 2020).

SSRR starts from an initial reward learned by AIRL (:mod:`vpil_data.imitation.airl`) and
its policy. The policy is run with ε-greedy noise at D-REX's schedule
(:mod:`vpil_data.imitation.noise_ranking`); each rollout's return under the initial
reward is measured, and a sigmoid is fitted to return against noise,

    R(η) = c / (1 + exp(k (η − x0))) + b                            (SSRR, section 4.2)

the noise–performance curve, which smooths out the initial reward's errors. A new reward
network is then regressed so that a snippet's predicted return matches the curve's value
at its rollout's noise, times the snippet's share of the rollout
(:meth:`~vpil_data.imitation.preferences.RewardEnsemble.fit` with ``regression``), and
PPO trains on it with T-REX's normalisation.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from vpil_data.imitation.airl import episode_return, load_reward
from vpil_data.imitation.method import Batch, Online
from vpil_data.imitation.noise_ranking import noisy_rollouts
from vpil_data.imitation.preferences import Ranked, RewardEnsemble, learned_reward, reward_progress


@dataclass(frozen=True)
class Sigmoid:
    """R(η) = c / (1 + exp(k (η − x0))) + b: decreasing in η when c, k > 0."""

    c: float
    k: float
    x0: float
    b: float

    def __call__(self, noise: np.ndarray | float) -> np.ndarray:
        return self.c / (1 + np.exp(self.k * (np.asarray(noise, dtype=np.float64) - self.x0))) + self.b


def fit_sigmoid(noise: np.ndarray, returns: np.ndarray, steps: int = 500) -> Sigmoid:
    """Least squares fit of :class:`Sigmoid` to (η, return) points (L-BFGS from a fixed start:
    the curve spans the returns' range, centred in the noise range)."""
    x = torch.as_tensor(noise, dtype=torch.float64)
    y = torch.as_tensor(returns, dtype=torch.float64)
    low, high = float(y.min()), float(y.max())
    scale = max(high - low, 1e-6)
    # fitted on returns scaled to [0, 1] so one start suits every env
    z = (y - low) / scale
    params = torch.tensor([1.0, 10.0, float(x.mean()), 0.0], dtype=torch.float64, requires_grad=True)
    optimiser = torch.optim.LBFGS([params], max_iter=steps, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        c, k, x0, b = params
        loss = (c / (1 + torch.exp(k * (x - x0))) + b - z).pow(2).mean()
        loss.backward()
        return loss

    optimiser.step(closure)
    c, k, x0, b = params.detach().tolist()
    return Sigmoid(c * scale, k, x0, b * scale + low)


def build(batch: Batch) -> Online:
    """SSRR from each member's AIRL run (``batch.starts_from``): its policy's noisy rollouts
    scored by its reward, the sigmoid fitted to score against noise, a reward regressed onto it."""
    config, seeds, initial = batch.config, batch.seeds, batch.starts_from

    def fit(ensemble: RewardEnsemble, rows) -> list[dict]:
        rollouts = noisy_rollouts([p.load() for p in initial], seeds, batch.spec, config.noise_ranking,
                                  config.adversarial.ppo.n_workers)
        include = config.preference.include_action
        scored, curves = [], []
        for policy, mine in zip(initial, rollouts):
            shaped = load_reward(policy.reward_record())
            levels = np.array([level.epsilon for level in mine for _ in level.returns])
            returns = np.array([episode_return(shaped, np.vstack([o, last]), a) for level in mine
                                for o, last, a in zip(level.observations, level.last_observations, level.actions)])
            curve = fit_sigmoid(levels, returns)  # the noise-performance curve (section 4.2)
            curves.append({"noise_levels": [level.epsilon for level in mine], "initial_returns": returns.tolist(),
                           "sigmoid": dataclasses.asdict(curve)})
            features = [f for level in mine for f in level.features(include)]
            scored.append(Ranked.from_groups([(float(curve(level)), [f]) for level, f in zip(levels, features)]))
        fitted = ensemble.fit(scored, reward_progress(batch), regression=True)
        return [fit | curve | {"initial_reward": policy.ref} for fit, curve, policy in zip(fitted, curves, initial)]

    return learned_reward(batch, fit)
