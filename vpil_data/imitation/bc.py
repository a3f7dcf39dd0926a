"""Behaviour cloning: maximum likelihood of the demonstrations' actions under the Gaussian policy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vpil_data.envs.spec import EnvInfo
from vpil_data.errors import InputError
from vpil_data.imitation.method import Batch, Offline
from vpil_data.nn import fit_keeping_best
from vpil_data.rl.policy import ActorCritic, PolicyConfig, RunningMeanStd


@dataclass(frozen=True)
class BCConfig:
    """Settings of behaviour cloning.

    Attributes:
        policy: network shape (the PPO learner's by default, so the methods compare).
        epochs: passes over the demonstrations.
        batch_size, learning_rate: Adam minibatches.
        validation: fraction held out; the epoch with the best held-out likelihood is kept.
    """

    policy: PolicyConfig = PolicyConfig()
    epochs: int = 50
    batch_size: int = 256
    learning_rate: float = 1e-3
    validation: float = 0.1

    def validate(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.learning_rate <= 0 or not 0 < self.validation < 1:
            raise InputError("BC needs positive epochs, batch size and learning rate, and validation in (0, 1)")


def train_bc(info: EnvInfo, observations: np.ndarray, actions: np.ndarray, config: BCConfig,
             seed: int) -> tuple[ActorCritic, dict[str, float]]:
    """Fit the policy's mean and log std to (s, a) pairs; returns the policy and its metrics.

    Every epoch of the configured number runs; the one with the best held-out NLL is kept.
    ``seed`` drives both the initial parameters (a private torch generator) and the split
    and minibatch order (a numpy one); torch's global generator is neither seeded nor drawn.

    Raises:
        InputError: the held-out NLL was never finite (training diverged).
    """
    config.validate()
    rng = np.random.default_rng(seed)
    policy = ActorCritic(info.obs_dim, info.act_dim, config.policy, generator=torch.Generator().manual_seed(seed))
    rms = RunningMeanStd(info.obs_dim)
    rms.update(observations)
    policy.set_normaliser(rms)  # the saved policy normalises raw observations itself
    x = policy.normalise(torch.as_tensor(observations, dtype=torch.float64))
    y = torch.as_tensor(actions, dtype=torch.float32)
    order = rng.permutation(len(x))
    n_val = max(1, int(len(x) * config.validation))
    val, train = order[:n_val], order[n_val:]
    parameters = [*policy.pi_body.parameters(), *policy.mean_head.parameters(), policy.log_std]
    optimiser = torch.optim.Adam(parameters, lr=config.learning_rate)
    nll = lambda idx: -policy.log_prob(policy.mean_head(policy.pi_body(x[idx])), y[idx]).mean()  # noqa: E731
    # No patience: a fixed number of epochs, the best of all kept.
    fit = fit_keeping_best(policy, optimiser, lambda batch: nll(train[batch]), lambda: nll(val), len(train),
                           config.batch_size, config.epochs, rng)
    if fit.best_epoch == 0:
        raise InputError(f"behaviour cloning diverged: the held-out NLL was never finite "
                         f"(learning rate {config.learning_rate})")
    return policy, {"validation_nll": fit.best_loss, "transitions": len(x)}


def build(batch: Batch) -> Offline:
    """Behaviour cloning on Γ+, one clone per member."""
    plus = batch.data.plus
    clones = [train_bc(batch.info, plus.observations, plus.actions, c.bc, c.seed) for c in batch.configs]
    return Offline([policy for policy, _ in clones], [fit for _, fit in clones])
