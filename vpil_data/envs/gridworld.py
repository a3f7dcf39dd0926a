"""A small slippery grid world with exact occupancy measures: the tabular check of Theorem 2.

The continuous-control pipeline can only estimate occupancy measures from samples. Here the
MDP is small enough to compute them exactly, so the identities of the paper (Theorem 2,
section 4.1) can be checked to floating-point precision, and the sample estimates built from
a simulated vague pairwise annotation can be checked for convergence to them.

**Model.** States are the cells of a ``size × size`` grid, ``s = row * size + col``.
Actions are up, right, down, left and (with ``stay=True``) stay. With probability
``1 − slip`` the intended action is executed; with probability ``slip`` an action drawn
uniformly from all actions (the intended one included) is executed instead. A move off the
grid leaves the agent where it is. The reward is ``goal_reward`` in the goal cell (whatever
the action) and ``step_reward`` elsewhere. With ``absorbing_goal=True`` every action in the
goal cell keeps the agent there; otherwise the goal is an ordinary cell (the optimal policy
stays on it, the slip sometimes moves it away). The start distribution ``mu0`` is uniform
over the ``start`` cells (default: the left column).

The arrays: ``P[s, a, s']`` (transition tensor), ``R[s, a]`` (reward), ``mu0[s]``.
A policy is an array ``pi[s, a] = π(a|s)`` whose rows sum to 1.

**Occupancy measure** (paper, section 3.1, normalised): ``p_π(s, a) = (1 − γ) Σ_t γ^t
Pr[s_t = s, a_t = a]``. With ``P_π[s, s'] = Σ_a π(a|s) P[s, a, s']`` the state-visitation
distribution at time ``t`` is ``μ_t = (P_π^T)^t μ0``, so the discounted state occupancy
``d = (1 − γ) Σ_t γ^t μ_t`` is the solution of the linear system::

    (I − γ P_π^T) d = (1 − γ) μ0,        p(s, a) = d(s) π(a|s),

solved once by :func:`numpy.linalg.solve` in :meth:`GridWorld.occupancy`. Equivalently,
``p`` is the unique solution of the Bellman flow constraint
``Σ_a p(s', a) = (1 − γ) μ0(s') + γ Σ_{s,a} P[s, a, s'] p(s, a)`` with ``p(s, ·) ∝ π(·|s)``.

**Episode model.** :meth:`GridWorld.sample_trajectories` runs every episode for a fixed
``horizon`` ``H`` (default :func:`default_horizon`: the smallest ``H`` with ``γ^H ≤ 1e-12``,
539 steps for γ = 0.95); there is no termination. :func:`empirical_occupancy` weighs step
``t`` of a trajectory of length ``T`` by ``(1 − γ) γ^t / (1 − γ^T)`` (the paper's weights,
normalised so that each trajectory's estimate sums to exactly 1) and averages over
trajectories. Its expectation is the *truncated* occupancy
``p_H = Σ_{t<H} (1 − γ) γ^t Pr[s_t, a_t] / (1 − γ^H)`` (:meth:`GridWorld.occupancy` with
``horizon=H``), which satisfies ``‖p_H − p‖₁ ≤ 2 γ^H / (1 − γ^H)``: at the default horizon
the estimator is unbiased for ``p`` up to ~2e-12 and consistent as the number of
trajectories grows. (Geometric-length episodes with the uniform weight ``(1 − γ)`` per step
would be exactly unbiased, but each trajectory's estimate would then sum to ``(1 − γ) T``
rather than 1, and its variance is larger; a fixed long horizon keeps every per-trajectory
estimate a distribution, as the paper's estimator is.)

**Vague pairwise feedback** (section 3.2, Theorem 2). A pool holds expert trajectories with
ratio α and non-expert ones; random pairs are formed; a mixed pair sends the expert to Γ+
and the non-expert to Γ−, a pair from the same source is split at random. Then
``p+ = (2α − α²) p_E + (1 − α)² p_NE`` and ``p− = α² p_E + (1 − α²) p_NE``
(:func:`vpil_data.feedback.vague_mixture_occupancies`), inverted by
:func:`vpil_data.feedback.recover_expert`. :meth:`GridWorld.sample_pool` draws a labelled
pool and :func:`vague_pairs` splits it with the pipeline's own annotator
(:func:`vpil_data.feedback.simulate_pairs`), so the exact checks test the functions the
stages run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np

from vpil_data.errors import InputError
from vpil_data.feedback import check_alpha, simulate_pairs

ACTION_NAMES = ("up", "right", "down", "left", "stay")
_MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1), (0, 0))

__all__ = [
    "ACTION_NAMES",
    "GridWorld",
    "Trajectory",
    "default_horizon",
    "empirical_occupancy",
    "noisy_policy",
    "uniform_policy",
    "vague_pairs",
]


def default_horizon(gamma: float, tol: float = 1e-12) -> int:
    """The smallest horizon ``H`` with ``γ^H ≤ tol`` (the discounted mass left after ``H`` steps)."""
    if not 0 < gamma < 1:
        raise InputError(f"gamma must be inside (0, 1), got {gamma}")
    if not 0 < tol < 1:
        raise InputError(f"tol must be inside (0, 1), got {tol}")
    return max(1, math.ceil(math.log(tol) / math.log(gamma)))


@dataclass(frozen=True)
class Trajectory:
    """One episode: ``states[t]``, ``actions[t]`` for ``t = 0 … T−1`` (integer indices)."""

    states: np.ndarray
    actions: np.ndarray

    def __len__(self) -> int:
        return int(self.states.shape[0])


def _rng(rng) -> np.random.Generator:
    if rng is None:
        raise InputError("pass a seeded numpy Generator (or an int seed) as rng")
    return np.random.default_rng(rng)


def uniform_policy(n_states: int, n_actions: int) -> np.ndarray:
    """``π(a|s) = 1 / n_actions`` everywhere."""
    return np.full((n_states, n_actions), 1.0 / n_actions)


def noisy_policy(policy: np.ndarray, epsilon: float) -> np.ndarray:
    """ε-greedy mixture ``(1 − ε) π + ε · uniform``: the non-expert demonstrators (e.g. ε = 0.5, 0.9)."""
    policy = np.asarray(policy, dtype=np.float64)
    if not 0 <= epsilon <= 1:
        raise InputError(f"epsilon must be in [0, 1], got {epsilon}")
    return (1.0 - epsilon) * policy + epsilon / policy.shape[1]


def empirical_occupancy(trajectories: Sequence[Trajectory], gamma: float, n_states: int,
                        n_actions: int) -> np.ndarray:
    """Average of the per-trajectory discounted occupancy estimates, shape ``[S, A]``.

    Step ``t`` of a trajectory of length ``T`` gets weight ``(1 − γ) γ^t / (1 − γ^T)``, so
    every trajectory's estimate sums to 1 (truncation does not bias the normalisation) and
    so does the average. See the module docstring for what it estimates.
    """
    if not 0 < gamma < 1:
        raise InputError(f"gamma must be inside (0, 1), got {gamma}")
    if len(trajectories) == 0:
        raise InputError("empirical_occupancy needs at least one trajectory")
    weights_by_length: dict[int, np.ndarray] = {}
    cells, weights = [], []
    for trajectory in trajectories:
        length = len(trajectory)
        if length == 0:
            raise InputError("empirical_occupancy got an empty trajectory")
        if length not in weights_by_length:
            t = np.arange(length)
            # (1 − γ) γ^t / (1 − γ^T); -expm1 keeps 1 − γ^T exact for short T.
            weights_by_length[length] = (1.0 - gamma) * gamma**t / -math.expm1(length * math.log(gamma))
        states = np.asarray(trajectory.states, dtype=np.int64)
        actions = np.asarray(trajectory.actions, dtype=np.int64)
        if states.shape != actions.shape or states.ndim != 1:
            raise InputError("a trajectory needs 1-d states and actions of the same length")
        if states.min() < 0 or states.max() >= n_states or actions.min() < 0 or actions.max() >= n_actions:
            raise InputError("trajectory has a state or action index out of range")
        cells.append(states * n_actions + actions)
        weights.append(weights_by_length[length])
    flat = np.concatenate(cells)
    total = np.bincount(flat, weights=np.concatenate(weights), minlength=n_states * n_actions)
    return total.reshape(n_states, n_actions) / len(trajectories)


def vague_pairs(trajectories: Sequence[Trajectory], is_expert: np.ndarray,
                rng) -> tuple[list[Trajectory], list[Trajectory]]:
    """Γ+ and Γ− as trajectory lists from a labelled pool, split by the pipeline's own
    annotator (:func:`vpil_data.feedback.simulate_pairs`, no flips)."""
    is_expert = np.asarray(is_expert, dtype=bool)
    if is_expert.shape != (len(trajectories),):
        raise InputError(f"{len(trajectories)} trajectories but {is_expert.shape} labels")
    experts, others = np.flatnonzero(is_expert).tolist(), np.flatnonzero(~is_expert).tolist()
    pairs = simulate_pairs(experts, others, 0.0, _rng(rng))
    return [trajectories[p.plus] for p in pairs], [trajectories[p.minus] for p in pairs]


@dataclass(frozen=True)
class GridWorld:
    """A slippery ``size × size`` grid with a rewarding goal cell (see the module docstring).

    Attributes:
        size: grid side; ``size**2`` states.
        slip: probability that the executed action is replaced by a uniformly random one.
        goal: ``(row, col)`` of the goal; default the bottom-right corner.
        start: start cells, ``mu0`` uniform over them; default the left column.
        gamma: discount factor of the occupancy measure and of the optimal policy.
        stay: include the fifth action "stay".
        goal_reward: reward for any action taken in the goal cell.
        step_reward: reward for any action taken elsewhere.
        absorbing_goal: every action in the goal cell stays there.
    """

    size: int = 5
    slip: float = 0.1
    goal: tuple[int, int] | None = None
    start: tuple[tuple[int, int], ...] | None = None
    gamma: float = 0.95
    stay: bool = True
    goal_reward: float = 1.0
    step_reward: float = 0.0
    absorbing_goal: bool = False

    def __post_init__(self) -> None:
        if int(self.size) != self.size or self.size < 1:
            raise InputError(f"size must be a positive integer, got {self.size}")
        if not 0 <= self.slip <= 1:
            raise InputError(f"slip must be in [0, 1], got {self.slip}")
        if not 0 < self.gamma < 1:
            raise InputError(f"gamma must be inside (0, 1), got {self.gamma}")
        goal = (self.size - 1, self.size - 1) if self.goal is None else tuple(int(x) for x in self.goal)
        start = tuple((r, 0) for r in range(self.size)) if self.start is None else \
            tuple(tuple(int(x) for x in cell) for cell in self.start)
        for cell in (goal, *start):
            if len(cell) != 2 or not all(0 <= x < self.size for x in cell):
                raise InputError(f"cell {cell} is not on the {self.size}×{self.size} grid")
        if not start:
            raise InputError("start needs at least one cell")
        object.__setattr__(self, "size", int(self.size))
        object.__setattr__(self, "goal", goal)
        object.__setattr__(self, "start", start)

    # -- the MDP ---------------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        return self.size * self.size

    @property
    def n_actions(self) -> int:
        return 5 if self.stay else 4

    def state(self, row: int, col: int) -> int:
        """State index of cell ``(row, col)``."""
        return row * self.size + col

    def cell(self, state: int) -> tuple[int, int]:
        """``(row, col)`` of a state index."""
        return divmod(int(state), self.size)

    @cached_property
    def P(self) -> np.ndarray:
        """Transition tensor ``P[s, a, s']`` (read-only)."""
        n, n_actions = self.size, self.n_actions
        moved = np.zeros((self.n_states, n_actions), dtype=np.int64)  # where action a really goes
        for s in range(self.n_states):
            row, col = self.cell(s)
            for a in range(n_actions):
                dr, dc = _MOVES[a]
                r, c = row + dr, col + dc
                moved[s, a] = self.state(r, c) if 0 <= r < n and 0 <= c < n else s
        executed = (1 - self.slip) * np.eye(n_actions) + self.slip / n_actions  # Pr[executed b | intended a]
        P = np.zeros((self.n_states, n_actions, self.n_states))
        for s in range(self.n_states):
            for b in range(n_actions):
                P[s, :, moved[s, b]] += executed[:, b]
        if self.absorbing_goal:
            g = self.state(*self.goal)
            P[g] = 0.0
            P[g, :, g] = 1.0
        P.setflags(write=False)
        return P

    @cached_property
    def R(self) -> np.ndarray:
        """Reward ``R[s, a]`` (read-only)."""
        R = np.full((self.n_states, self.n_actions), float(self.step_reward))
        R[self.state(*self.goal)] = float(self.goal_reward)
        R.setflags(write=False)
        return R

    @cached_property
    def mu0(self) -> np.ndarray:
        """Start distribution ``mu0[s]``: uniform over the start cells (read-only)."""
        mu0 = np.zeros(self.n_states)
        for cell in self.start:
            mu0[self.state(*cell)] += 1.0 / len(self.start)
        mu0.setflags(write=False)
        return mu0

    def check_policy(self, policy: np.ndarray) -> np.ndarray:
        """``policy`` as a float array, after checking shape ``[S, A]``, signs and row sums."""
        policy = np.asarray(policy, dtype=np.float64)
        if policy.shape != (self.n_states, self.n_actions):
            raise InputError(f"policy must have shape {(self.n_states, self.n_actions)}, got {policy.shape}")
        if (policy < 0).any() or not np.allclose(policy.sum(axis=1), 1.0, rtol=0, atol=1e-9):
            raise InputError("policy rows must be probability vectors")
        return policy

    def state_transitions(self, policy: np.ndarray) -> np.ndarray:
        """``P_π[s, s'] = Σ_a π(a|s) P[s, a, s']``."""
        return np.einsum("sa,sat->st", self.check_policy(policy), self.P)

    # -- policies --------------------------------------------------------------------------

    def uniform_policy(self) -> np.ndarray:
        return uniform_policy(self.n_states, self.n_actions)

    def value_iteration(self, gamma: float | None = None, tol: float = 1e-12,
                        max_iter: int = 100_000) -> np.ndarray:
        """Optimal ``Q[s, a]`` by value iteration, stopped when ``max |V_{k+1} − V_k| ≤ tol``."""
        gamma = self.gamma if gamma is None else float(gamma)
        if not 0 < gamma < 1:
            raise InputError(f"gamma must be inside (0, 1), got {gamma}")
        value = np.zeros(self.n_states)
        for _ in range(max_iter):
            q = self.R + gamma * self.P @ value
            new_value = q.max(axis=1)
            if np.max(np.abs(new_value - value)) <= tol:
                return self.R + gamma * self.P @ new_value
            value = new_value
        raise RuntimeError(f"value iteration did not converge in {max_iter} iterations")

    def optimal_policy(self, gamma: float | None = None, tie_tol: float = 1e-9) -> np.ndarray:
        """Deterministic greedy policy of :meth:`value_iteration` (the expert), one-hot rows.

        Actions within ``tie_tol`` of the best are ties, broken towards the lowest index so
        that rounding noise cannot change the policy.
        """
        q = self.value_iteration(gamma)
        best = np.argmax(q >= q.max(axis=1, keepdims=True) - tie_tol, axis=1)
        return np.eye(self.n_actions)[best]

    def policy_values(self, policy: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        """``V_π = (I − γ P_π)^{-1} r_π`` with ``r_π(s) = Σ_a π(a|s) r[s, a]``; ``r`` defaults to ``R``."""
        policy = self.check_policy(policy)
        r_pi = (policy * self._reward(reward)).sum(axis=1)
        return np.linalg.solve(np.eye(self.n_states) - self.gamma * self.state_transitions(policy), r_pi)

    def action_values(self, policy: np.ndarray, reward: np.ndarray | None = None) -> np.ndarray:
        """``Q_π[s, a] = r[s, a] + γ Σ_s' P[s, a, s'] V_π(s')``; ``r`` defaults to ``R``."""
        reward = self._reward(reward)
        return reward + self.gamma * self.P @ self.policy_values(policy, reward)

    def _reward(self, reward: np.ndarray | None) -> np.ndarray:
        if reward is None:
            return self.R
        reward = np.asarray(reward, dtype=np.float64)
        if reward.shape != (self.n_states, self.n_actions):
            raise InputError(f"reward must have shape {(self.n_states, self.n_actions)}, got {reward.shape}")
        return reward

    def expected_return(self, policy: np.ndarray) -> float:
        """``E[Σ_t γ^t r_t] = μ0 · V_π`` (equal to ``Σ p_π R / (1 − γ)``)."""
        return float(self.mu0 @ self.policy_values(policy))

    # -- occupancy measures ----------------------------------------------------------------

    def occupancy(self, policy: np.ndarray, horizon: int | None = None) -> np.ndarray:
        """Exact normalised discounted occupancy ``p_π[s, a]``.

        ``horizon=None``: ``d = (1 − γ) (I − γ P_π^T)^{-1} μ0`` by one linear solve, then
        ``p(s, a) = d(s) π(a|s)``; round-off negatives (unreachable states) are clipped to 0
        and the result renormalised (a change at the 1e-16 level).

        ``horizon=H``: the truncated occupancy ``Σ_{t<H} (1 − γ) γ^t μ_t(s) π(a|s) / (1 − γ^H)``,
        the exact expectation of :func:`empirical_occupancy` over ``H``-step trajectories.
        """
        policy = self.check_policy(policy)
        p_pi = self.state_transitions(policy)
        gamma = self.gamma
        if horizon is None:
            d = np.linalg.solve(np.eye(self.n_states) - gamma * p_pi.T, (1.0 - gamma) * self.mu0)
        else:
            if int(horizon) != horizon or horizon < 1:
                raise InputError(f"horizon must be a positive integer, got {horizon}")
            d, mu, weight = np.zeros(self.n_states), self.mu0.copy(), 1.0 - gamma
            for _ in range(int(horizon)):
                d += weight * mu
                mu, weight = mu @ p_pi, weight * gamma
            d /= -math.expm1(int(horizon) * math.log(gamma))
        d = np.maximum(d, 0.0)
        d /= d.sum()
        return d[:, None] * policy

    def empirical_occupancy(self, trajectories: Sequence[Trajectory]) -> np.ndarray:
        """:func:`empirical_occupancy` with this world's ``γ``, ``S`` and ``A``."""
        return empirical_occupancy(trajectories, self.gamma, self.n_states, self.n_actions)

    # -- sampling --------------------------------------------------------------------------

    def sample_trajectories(self, policy: np.ndarray, n: int, horizon: int | None = None,
                            rng=None) -> list[Trajectory]:
        """``n`` episodes of exactly ``horizon`` steps (default :func:`default_horizon`) under ``policy``.

        ``s_0 ~ μ0``, ``a_t ~ π(·|s_t)``, ``s_{t+1} ~ P[s_t, a_t, ·]``; the ``n`` episodes are
        simulated together by inverse-CDF sampling from ``rng`` (a Generator or an int seed).
        """
        policy = self.check_policy(policy)
        rng = _rng(rng)
        horizon = default_horizon(self.gamma) if horizon is None else horizon
        if int(horizon) != horizon or horizon < 1:
            raise InputError(f"horizon must be a positive integer, got {horizon}")
        if int(n) != n or n < 0:
            raise InputError(f"n must be a non-negative integer, got {n}")
        n, horizon = int(n), int(horizon)
        if n == 0:
            return []
        policy_cdf = np.cumsum(policy, axis=1)
        policy_cdf[:, -1] = np.inf  # u < 1 always lands inside, whatever the rounding of the sums
        transition_cdf = np.cumsum(self.P, axis=2)
        transition_cdf[:, :, -1] = np.inf
        start_cdf = np.cumsum(self.mu0)
        start_cdf[-1] = np.inf
        states = np.empty((n, horizon), dtype=np.int64)
        actions = np.empty((n, horizon), dtype=np.int64)
        s = (rng.random(n)[:, None] >= start_cdf[None, :]).sum(axis=1)
        for t in range(horizon):
            a = (rng.random(n)[:, None] >= policy_cdf[s]).sum(axis=1)
            states[:, t], actions[:, t] = s, a
            s = (rng.random(n)[:, None] >= transition_cdf[s, a]).sum(axis=1)
        return [Trajectory(states[i], actions[i]) for i in range(n)]

    def stop_at_goal(self, trajectories: Sequence[Trajectory]) -> list[Trajectory]:
        """Each trajectory cut after its first step in the goal cell: episodes that terminate there.

        :meth:`sample_trajectories` runs every episode for the full horizon; cut so, a
        policy that reaches the goal quickly has short episodes and one that does not keeps
        long ones, the unequal lengths of a terminating task (the goal's step, whose reward
        is collected, is the last one kept). A trajectory that never reaches the goal is
        returned unchanged.
        """
        goal = self.state(*self.goal)
        cut = []
        for trajectory in trajectories:
            arrivals = np.flatnonzero(np.asarray(trajectory.states) == goal)
            end = int(arrivals[0]) + 1 if arrivals.size else len(trajectory)
            cut.append(Trajectory(trajectory.states[:end], trajectory.actions[:end]))
        return cut

    def sample_pool(self, expert_policy: np.ndarray, nonexpert_policies: Sequence[np.ndarray],
                    alpha: float, n: int, horizon: int | None = None, rng=None,
                    nonexpert_weights: Sequence[float] | None = None,
                    exact_ratio: bool = False) -> tuple[list[Trajectory], np.ndarray]:
        """A mixture pool of ``n`` trajectories and its expert labels.

        Each trajectory is an expert one with probability ``alpha`` (i.i.d., the model of
        Theorem 2), otherwise from non-expert policy ``k`` with probability
        ``nonexpert_weights[k]`` (default uniform), so ``p_NE = Σ_k w_k p_k``. With
        ``exact_ratio=True`` the pool has exactly ``round(alpha * n)`` experts at random
        positions instead (the project's annotator draws its pool so); random disjoint pairs of
        an even ``n`` then put an expected fraction ``α (2 − α − 1/n) / (1 − 1/n)`` of experts in
        Γ+, off Theorem 2 by O(1/n).
        """
        rng = _rng(rng)
        alpha = check_alpha(alpha, low_open=False, high_open=False)
        if not nonexpert_policies and alpha < 1:
            raise InputError("alpha < 1 needs at least one non-expert policy")
        k = len(nonexpert_policies)
        if nonexpert_weights is None:
            weights = np.full(k, 1.0 / k) if k else np.zeros(0)
        else:
            weights = np.asarray(nonexpert_weights, dtype=np.float64)
            if weights.shape != (k,) or (weights < 0).any() or not np.isclose(weights.sum(), 1.0):
                raise InputError("nonexpert_weights must be a probability vector, one weight per policy")
        if exact_ratio:
            is_expert = np.zeros(n, dtype=bool)
            is_expert[rng.permutation(n)[: int(round(alpha * n))]] = True
        else:
            is_expert = rng.random(n) < alpha
        source = np.zeros(n, dtype=np.int64)  # 0: expert, k + 1: non-expert policy k
        n_others = int((~is_expert).sum())
        if n_others:
            source[~is_expert] = 1 + rng.choice(k, size=n_others, p=weights)
        pool: list[Trajectory | None] = [None] * n
        for index, policy in enumerate([expert_policy, *nonexpert_policies]):
            where = np.flatnonzero(source == index)
            for i, trajectory in zip(where, self.sample_trajectories(policy, where.size, horizon, rng)):
                pool[i] = trajectory
        return pool, is_expert  # type: ignore[return-value]
