"""Augmented Random Search for continuous control, in one file (CleanRL style).

Mania, Guy & Recht, "Simple random search of static linear policies is competitive for
reinforcement learning" (NeurIPS 2018), Algorithm 2 (ARS V2-t): a linear policy on
normalised observations, improved along random directions of parameter space, each
direction scored by a pair of antithetic rollouts, the best ``top_directions`` kept, the
step scaled by the std of their returns.

Why it is here: vpil's demonstrators must reach the paper's Table-1 experts on a 2-core
CPU. Off-policy actor-critics (the paper used DDPG; TD3 and SAC are its successors) are
bound by their networks' matmuls there, about 110 env steps a second for TD3 on Hopper,
some 2.5 hours per million steps, while ARS does no backpropagation at all: its cost is
the physics, which the env workers spread over both cores. ARS's linear policies also
reach those returns in a few million steps (the ARS paper's Table 1).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.rl.policy import LinearPolicy, RunningMeanStd
from vpil_data.rl.training import CheckpointFn, ProgressFn, SeedCheckpointFn, TrainResult
from vpil_data.rl.vec_env import NO_SEED, VecEnv


@dataclass(frozen=True)
class ARSConfig:
    """ARS hyperparameters; the defaults are the ARS paper's Hopper-v1 ones (its Table 9).

    Attributes:
        n_directions: random directions per iteration (N); each costs two episodes.
        top_directions: directions whose update is used (b ≤ N), ranked by max(r+, r−).
        step_size: α, the update's step size.
        noise: ν, the std of the parameter perturbation.
        normalize_obs: V2: normalise observations by the running mean and std of every
            state visited so far (V1 when False).
        reward_shift: subtracted from every reward while training (not in evaluation): the
            ARS paper removes Hopper's and Walker2d's survival bonus of 1 so that standing
            still is not a local optimum.
        action_noise: std of the Gaussian added in the saved policy's sampled mode, as a
            fraction of the action range's half-width (training itself is noise-free).
        n_workers: env-stepping processes (``None`` = all cores).
    """

    n_directions: int = 8
    top_directions: int = 4
    step_size: float = 0.01
    noise: float = 0.025
    normalize_obs: bool = True
    reward_shift: float = 0.0
    action_noise: float = 0.1
    n_workers: int | None = None

    def validate(self) -> None:
        if self.n_directions < 1 or not 1 <= self.top_directions <= self.n_directions:
            raise InputError("ARS needs n_directions >= 1 and 1 <= top_directions <= n_directions")
        if self.step_size <= 0 or self.noise <= 0 or self.action_noise < 0:
            raise InputError("ARS needs a positive step_size and noise and a non-negative action_noise")


PRESETS: dict[str, ARSConfig] = {
    # The ARS paper's Table 9 (V1 for Swimmer, V2-t elsewhere), with its survival-bonus shift
    # for Hopper and Walker2d.
    "Swimmer-v5": ARSConfig(n_directions=1, top_directions=1, step_size=0.02, noise=0.01, normalize_obs=False),
    "Hopper-v5": ARSConfig(n_directions=8, top_directions=4, step_size=0.01, noise=0.025, reward_shift=1.0),
    "HalfCheetah-v5": ARSConfig(n_directions=32, top_directions=4, step_size=0.02, noise=0.03),
    "Walker2d-v5": ARSConfig(n_directions=40, top_directions=30, step_size=0.03, noise=0.025, reward_shift=1.0),
}
"""Per-env ARS settings; other envs get :class:`ARSConfig`'s defaults."""


def preset(env_id: str) -> ARSConfig:
    """The ARS settings for ``env_id``: its :data:`PRESETS` entry, else the defaults."""
    return PRESETS.get(env_id, ARSConfig())


def rollouts(envs: VecEnv, weights: np.ndarray, obs_mean: np.ndarray, obs_std: np.ndarray, seeds: np.ndarray,
             reward_shift: float, active: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """One episode per active env, env ``i`` acting with the linear map ``weights[i]`` on
    observations normalised by its row of ``obs_mean`` and ``obs_std``.

    Returns shifted returns, unshifted returns, lengths, and per vector step the
    observations of the envs still running (for the normalisers), with their env indices.
    Envs whose episode has ended sit idle until the last one ends.
    """
    n = envs.n_envs
    obs = envs.reset(np.where(active, seeds, NO_SEED))
    active = active.copy()
    returns, lengths = np.zeros(n), np.zeros(n, dtype=int)
    seen = [(obs[active], np.flatnonzero(active))]
    while active.any():
        actions = np.einsum("kij,kj->ki", weights, (obs - obs_mean) / obs_std)
        result = envs.step(actions, np.full(n, NO_SEED), active)
        returns += np.where(active, result.rewards, 0.0)
        lengths += active
        active &= ~result.done
        obs = result.obs
        seen.append((obs[active], np.flatnonzero(active)))
    return returns - reward_shift * lengths, returns, lengths, seen


def update(weight: np.ndarray, directions: np.ndarray, plus: np.ndarray, minus: np.ndarray,
           config: ARSConfig) -> np.ndarray:
    """Algorithm 2, line 7: M + α / (b σ_R) Σ_{top b} (r+ − r−) δ_k.

    The top b directions are those with the largest max(r+, r−); σ_R is the std of their
    2b returns.
    """
    top = np.argsort(-np.maximum(plus, minus), kind="stable")[: config.top_directions]
    spread = np.concatenate([plus[top], minus[top]]).std()
    step = np.tensordot(plus[top] - minus[top], directions[top], axes=1)
    return weight + config.step_size / (config.top_directions * max(spread, 1e-8)) * step


def train(
    spec: EnvSpec,
    config: ARSConfig,
    total_steps: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint_every: int | None = None,
    on_checkpoint: CheckpointFn | None = None,
) -> TrainResult:
    """Run ARS on the env's own reward until ``total_steps`` env steps have been taken.

    ``on_checkpoint(step, policy)`` is called at step 0, at the first iteration boundary
    past every multiple of ``checkpoint_every``, and at the end, with the live policy: copy
    what you need. Randomness: one numpy generator from ``seed`` draws the directions and
    the episodes' reset seeds.
    """
    result, = train_seeds(spec, config, total_steps, [seed], progress, checkpoint_every,
                          on_checkpoint and (lambda k, step, policy: on_checkpoint(step, policy)))
    return result


def train_seeds(
    spec: EnvSpec,
    config: ARSConfig,
    total_steps: int,
    seeds: Sequence[int],
    progress: ProgressFn | None = None,
    checkpoint_every: int | None = None,
    on_checkpoint: SeedCheckpointFn | None = None,
) -> list[TrainResult]:
    """ARS of every seed at once: their 2N perturbations each in one vector of envs.

    Each seed's run is the one :func:`train` makes of it (its own generator, normaliser,
    step count and checkpoints; a seed that reaches ``total_steps`` stops while the others
    go on). ``on_checkpoint(k, step, policy)`` as :func:`train`'s, for seed index ``k``;
    ``progress`` gets the least step count of the seeds.
    """
    config.validate()
    if total_steps < 1:
        raise InputError(f"ARS needs a positive step budget, got {total_steps}")
    info = spec.describe()
    k, n = len(seeds), config.n_directions
    rngs = [np.random.default_rng(seed) for seed in seeds]
    policies = [LinearPolicy(info.obs_dim, info.act_dim, info.action_low, info.action_high, config.action_noise)
                for _ in seeds]
    normalisers = [RunningMeanStd(info.obs_dim) if config.normalize_obs else None for _ in seeds]
    episodes: list[list[tuple[int, float, int]]] = [[] for _ in seeds]
    steps, next_checkpoint = np.zeros(k, dtype=np.int64), np.zeros(k, dtype=np.int64)
    start = time.perf_counter()
    rows = np.arange(k * 2 * n).reshape(k, 2 * n)  # seed s's envs: its N "+" perturbations, then its N "−"
    with VecEnv(spec, k * 2 * n, config.n_workers) as envs:
        while (steps < total_steps).any():
            running = steps < total_steps
            weights = np.zeros((k, 2 * n, info.act_dim, info.obs_dim))
            directions = np.zeros((k, n, info.act_dim, info.obs_dim))
            reset_seeds = np.zeros((k, 2 * n), dtype=np.int64)
            for s in np.flatnonzero(running):
                if on_checkpoint and checkpoint_every and steps[s] >= next_checkpoint[s]:
                    on_checkpoint(int(s), int(steps[s]), policies[s])
                    next_checkpoint[s] = steps[s] + checkpoint_every
                # Algorithm 2, line 4: N directions δ_k; lines 5-6: the antithetic pair M ± ν δ_k
                directions[s] = rngs[s].standard_normal((n, info.act_dim, info.obs_dim))
                weights[s] = policies[s].weight[None] + config.noise * np.concatenate([directions[s], -directions[s]])
                # both members of a pair start from the same state, so their difference is the direction's
                pair_seeds = rngs[s].integers(0, 2**31 - 1, n)
                reset_seeds[s] = np.concatenate([pair_seeds, pair_seeds])
            means = np.repeat(np.stack([p.obs_mean for p in policies]), 2 * n, axis=0)
            stds = np.repeat(np.stack([p.obs_std for p in policies]), 2 * n, axis=0)
            shifted, returns, lengths, seen = rollouts(envs, weights.reshape(k * 2 * n, info.act_dim, info.obs_dim),
                                                       means, stds, reset_seeds.reshape(-1), config.reward_shift,
                                                       np.repeat(running, 2 * n))
            for s in np.flatnonzero(running):
                mine = rows[s]
                steps[s] += int(lengths[mine].sum())
                episodes[s] += [(int(steps[s]), float(r), int(t)) for r, t in zip(returns[mine], lengths[mine])]
                policies[s].weight = update(policies[s].weight, directions[s], shifted[mine[:n]], shifted[mine[n:]], config)
                if normalisers[s] is not None:  # line 8: statistics of every state seen so far
                    normalisers[s].update(np.concatenate([obs[(ids >= mine[0]) & (ids <= mine[-1])] for obs, ids in seen]))
                    policies[s].set_normaliser(normalisers[s])
            if progress:
                last = returns[rows[running]]
                progress(int(steps.min()), {"return": float(last.mean()), "return_max": float(last.max()),
                                            "steps_per_s": float(steps.sum()) / (time.perf_counter() - start)})
    wall = time.perf_counter() - start
    for s in range(k):
        if on_checkpoint:
            on_checkpoint(s, int(steps[s]), policies[s])
    return [TrainResult(policies[s], episodes[s], int(steps[s]), wall) for s in range(k)]
