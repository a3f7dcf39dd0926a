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

import numpy as np

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.rl.policy import LinearPolicy, RunningMeanStd
from vpil_data.rl.training import CheckpointFn, ProgressFn, TrainResult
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


def rollouts(envs: VecEnv, weights: np.ndarray, policy: LinearPolicy, seeds: np.ndarray,
             reward_shift: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
    """One episode per env, env ``k`` acting with the linear map ``weights[k]``.

    Returns shifted returns, unshifted returns, lengths, and the observations seen (for the
    normaliser). Envs whose episode has ended sit idle until the last one ends.
    """
    n = envs.n_envs
    obs = envs.reset(seeds)
    active = np.ones(n, dtype=bool)
    returns, lengths = np.zeros(n), np.zeros(n, dtype=int)
    seen = [obs]
    while active.any():
        actions = np.einsum("kij,kj->ki", weights, policy.normalise(obs))
        result = envs.step(actions, np.full(n, NO_SEED), active)
        returns += np.where(active, result.rewards, 0.0)
        lengths += active
        active &= ~result.done
        obs = result.obs
        seen.append(obs[active])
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
    config.validate()
    if total_steps < 1:
        raise InputError(f"ARS needs a positive step budget, got {total_steps}")
    info = spec.describe()
    rng = np.random.default_rng(seed)
    policy = LinearPolicy(info.obs_dim, info.act_dim, info.action_low, info.action_high, config.action_noise)
    rms = RunningMeanStd(info.obs_dim) if config.normalize_obs else None
    episodes: list[tuple[int, float, int]] = []
    steps, next_checkpoint, start, stats = 0, 0, time.perf_counter(), {}
    n = config.n_directions
    with VecEnv(spec, 2 * n, config.n_workers) as envs:
        while steps < total_steps:
            if on_checkpoint and checkpoint_every and steps >= next_checkpoint:
                on_checkpoint(steps, policy)
                next_checkpoint = steps + checkpoint_every
            # Algorithm 2, line 4: N directions δ_k; lines 5-6: the antithetic pair M ± ν δ_k
            directions = rng.standard_normal((n, info.act_dim, info.obs_dim))
            weights = policy.weight[None] + config.noise * np.concatenate([directions, -directions])
            seeds = rng.integers(0, 2**31 - 1, n)
            # both members of a pair start from the same state, so their difference is the direction's
            shifted, returns, lengths, seen = rollouts(envs, weights, policy, np.concatenate([seeds, seeds]),
                                                       config.reward_shift)
            steps += int(lengths.sum())
            episodes += [(steps, float(r), int(t)) for r, t in zip(returns, lengths)]
            policy.weight = update(policy.weight, directions, shifted[:n], shifted[n:], config)
            if rms is not None:  # line 8: statistics of every state seen so far
                rms.update(np.concatenate(seen))
                policy.set_normaliser(rms)
            stats = {"return": float(returns.mean()), "return_max": float(returns.max()),
                     "steps_per_s": steps / (time.perf_counter() - start)}
            if progress:
                progress(steps, stats)
    if on_checkpoint:
        on_checkpoint(steps, policy)
    return TrainResult(policy, episodes, steps, time.perf_counter() - start)
