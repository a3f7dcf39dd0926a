"""Adversarial imitation on the tabular grid world, with every estimate exact.

What it computes. The loop of :mod:`vpil_data.imitation.adversarial` on a
:class:`~vpil_data.envs.gridworld.GridWorld`, one free discriminator logit per (s, a) cell and
no sampling anywhere. Each iteration

1. computes the policy's exact occupancy ``p_π`` (:meth:`GridWorld.occupancy`);
2. sets the discriminator to its optimum for the objective's own terms given ``p_π`` and the
   fixed sources' occupancies (:func:`objectives.optimal_logits`; for COMPILER, eq. 8's
   ``σ(z*) = (1+α) p+ / ((1+α) p+ + 2α p_π + (1−α) p−)``);
3. turns it into the objective's policy reward ``r = REWARDS[objective.reward](z*)``;
4. takes one natural policy gradient step on the MDP with reward ``r``: for a softmax policy
   it is ``π(a|s) ← π(a|s) exp(η Q_π^r(s, a)) / Σ_b π(b|s) exp(η Q_π^r(s, b))`` (Kakade 2001;
   Agarwal et al. 2021, eq. 12), i.e. mirror-descent policy iteration.

Why. With a best-response discriminator the reward's gradient is the gradient of the
objective's divergence (Danskin's theorem), so the loop converges to the policy whose
occupancy minimises it: ``p_E`` for COMPILER at the true α (Theorem 2: ``(1+α) p+ = 2α p_E +
(1−α) p−``), ``p+`` for GAIL trained on Γ+. Without network or sampling error, what the loop
reaches is a property of the objective alone, which is what the tests check.
"""

from __future__ import annotations

import numpy as np
import torch

from vpil_data.envs.gridworld import GridWorld
from vpil_data.feedback import total_variation
from vpil_data.errors import InputError
from vpil_data.imitation import objectives
from vpil_data.imitation.objectives import Objective

__all__ = ["imitate", "optimal_reward", "total_variation"]


def optimal_reward(objective: Objective, occupancies: dict[str, np.ndarray]) -> np.ndarray:
    """The objective's policy reward ``r[s, a]`` under its best-response discriminator.

    ``occupancies`` maps every source of the objective (the policy's included) to its
    occupancy ``[S, A]``. A cell that no source reaches has no optimal logit (nan); no policy
    visits it either, so its reward is set to 0, which keeps the policy evaluation finite.
    """
    missing = [source for source in objective.sources if source not in occupancies]
    if missing:
        raise InputError(f"objective {objective.name} needs the occupancy of {', '.join(missing)}")
    densities = {source: torch.as_tensor(occupancies[source], dtype=torch.float64) for source in objective.sources}
    reward = objectives.REWARDS[objective.reward](objectives.optimal_logits(objective, densities))
    return torch.nan_to_num(reward, nan=0.0).numpy()


def imitate(world: GridWorld, objective: Objective, sources: dict[str, np.ndarray], iterations: int,
            step_size: float, policy: np.ndarray | None = None) -> np.ndarray:
    """The policy after ``iterations`` rounds of the loop in the module docstring.

    Args:
        world: the MDP.
        objective: which sources the discriminator sees, their labels and weights, the reward.
        sources: the occupancy ``[S, A]`` of every fixed source of ``objective`` (Γ+, Γ−, expert).
        iterations: discriminator-then-policy rounds.
        step_size: the natural gradient step ``η``.
        policy: the start, default uniform; it needs full support (the softmax keeps it), so
            that no cell the demonstrations reach is one the policy cannot.
    """
    if objectives.POLICY not in objective.sources:
        raise InputError(f"objective {objective.name} has no policy term to imitate with")
    if iterations < 0 or step_size <= 0:
        raise InputError("imitate needs iterations >= 0 and a positive step size")
    policy = world.uniform_policy() if policy is None else world.check_policy(policy)
    if (policy <= 0).any():
        raise InputError("the starting policy needs full support")
    log_policy = np.log(policy)
    for _ in range(iterations):
        reward = optimal_reward(objective, {**sources, objectives.POLICY: world.occupancy(policy)})
        # Kept in log space so that actions the step suppresses never underflow to exactly 0.
        log_policy = log_policy + step_size * world.action_values(policy, reward)
        if not np.isfinite(log_policy).all():
            raise RuntimeError(f"the policy step diverged at step size {step_size}: take a smaller one")
        log_policy -= log_policy.max(axis=1, keepdims=True)
        log_policy -= np.log(np.exp(log_policy).sum(axis=1, keepdims=True))
        policy = np.exp(log_policy)
    return policy
