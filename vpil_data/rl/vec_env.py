"""Vectorised env stepping over worker processes, one slice of envs per core.

SB3's SubprocVecEnv starts one process per env; on a 2-core machine 32 processes mostly
fight over the cores. Here each worker owns a contiguous slice of the envs and steps them
in a loop, so ``n_workers`` (default: the number of cores) processes do all the physics
(the calling process is one of them) and exchange one message per worker per step.

Episodes reset automatically. ``step`` returns the observation that starts the next
episode for envs that finished, and the true last observation of the finished episode in
``final_obs`` (needed to bootstrap the value of truncated episodes). Each env can be told
the seed of its next episode, which is how pools record a seed per episode.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from vpil_data.envs.fast import fast_stepper
from vpil_data.envs.spec import EnvSpec

NO_SEED = -1


@dataclass
class StepResult:
    obs: np.ndarray  # (n_envs, obs_dim) float64: next observation (a reset one where done)
    rewards: np.ndarray  # (n_envs,) float64
    terminated: np.ndarray  # (n_envs,) bool
    truncated: np.ndarray  # (n_envs,) bool
    final_obs: np.ndarray  # (n_envs, obs_dim): last observation of a finished episode, else NaN

    @property
    def done(self) -> np.ndarray:
        return self.terminated | self.truncated


class _PlainStepper:
    """The :class:`FastStepper` interface over ``env.step``, for envs it does not cover."""

    def __init__(self, env) -> None:
        self.env = env

    def reset(self, seed: int | None) -> np.ndarray:
        return self.env.reset(seed=seed)[0]

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated


class _EnvSlice:
    """A few envs stepped in a loop; the body of a worker process (and of the calling one)."""

    def __init__(self, spec: EnvSpec, count: int, fast: bool = True) -> None:
        self.envs = [spec.make() for _ in range(count)]
        self.steppers = [(fast and fast_stepper(env)) or _PlainStepper(env) for env in self.envs]
        self.low = self.envs[0].action_space.low
        self.high = self.envs[0].action_space.high

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        return np.stack([stepper.reset(_seed(s)) for stepper, s in zip(self.steppers, seeds)])

    def step(self, actions: np.ndarray, next_seeds: Sequence[int], active: np.ndarray):
        obs_dim = self.envs[0].observation_space.shape[0]
        n = len(self.envs)
        obs = np.empty((n, obs_dim))
        final_obs = np.full((n, obs_dim), np.nan)
        rewards = np.empty(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        actions = np.clip(actions, self.low, self.high)
        for i, stepper in enumerate(self.steppers):
            if not active[i]:  # idle: no physics, zeros out
                obs[i], rewards[i] = 0.0, 0.0
                continue
            o, r, term, trunc = stepper.step(actions[i])
            rewards[i], terminated[i], truncated[i] = r, term, trunc
            if term or trunc:
                final_obs[i] = o
                o = stepper.reset(_seed(next_seeds[i]))
            obs[i] = o
        return obs, rewards, terminated, truncated, final_obs

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _seed(value: int) -> int | None:
    return None if value == NO_SEED else int(value)


def die_with_parent() -> None:
    """Linux: have the kernel kill this worker when the process that started it dies (even by
    SIGKILL, which runs no cleanup); elsewhere the closed pipe below does it, a step later."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker(remote, parent_ends, spec: EnvSpec, count: int, fast: bool) -> None:
    die_with_parent()
    # A forked worker holds copies of the parent's pipe ends; with them open it would never
    # see EOF when the parent dies, and would wait forever.
    for end in parent_ends:
        end.close()
    if os.getppid() == 1:  # the parent died before the line above took effect
        return
    envs = _EnvSlice(spec, count, fast)
    try:
        while True:
            command, *args = remote.recv()
            if command == "step":
                remote.send(envs.step(*args))
            elif command == "reset":
                remote.send(envs.reset(*args))
            elif command == "close":
                break
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        envs.close()
        remote.close()


class VecEnv:
    """``n_envs`` copies of an env, stepped by ``n_workers`` processes.

    Args:
        spec: the env to make.
        n_envs: number of env copies.
        n_workers: processes that step them, the calling process included; ``None`` uses
            every core (at most ``n_envs``); ``1`` steps everything in the calling process.
        fast: step supported MuJoCo envs with :mod:`vpil_data.envs.fast` (bit-identical
            results, a fraction of gymnasium's Python overhead).
    """

    def __init__(self, spec: EnvSpec, n_envs: int, n_workers: int | None = None, fast: bool = True) -> None:
        if n_envs < 1:
            raise ValueError("n_envs must be positive")
        self.spec = spec
        self.n_envs = n_envs
        n_workers = min(n_envs, n_workers or os.cpu_count() or 1)
        bounds = np.linspace(0, n_envs, n_workers + 1).astype(int)
        self._slices = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        # The calling process steps the first slice itself while the workers step the
        # others: it would sit idle waiting for them otherwise.
        self._local: _EnvSlice | None = _EnvSlice(spec, self._slices[0].stop, fast)
        self.action_low, self.action_high = self._local.low, self._local.high  # every step clips to these
        self._remotes = []
        self._processes = []
        # fork: workers start in milliseconds and user scripts need no __main__ guard;
        # they never touch torch, so the parent's thread pools are no hazard.
        context = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        for part in self._slices[1:]:
            here, there = context.Pipe()
            process = context.Process(target=_worker, args=(there, [here, *self._remotes], spec,
                                                            part.stop - part.start, fast), daemon=True)
            process.start()
            there.close()
            self._remotes.append(here)
            self._processes.append(process)

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        """Reset every env with its seed (``NO_SEED`` for none); return the first observations."""
        seeds = np.asarray(seeds, dtype=np.int64)
        for remote, part in zip(self._remotes, self._slices[1:]):
            remote.send(("reset", seeds[part]))
        first = self._local.reset(seeds[self._slices[0]])
        return np.concatenate([first] + [remote.recv() for remote in self._remotes])

    def step(self, actions: np.ndarray, next_seeds: Sequence[int] | None = None,
             active: np.ndarray | None = None) -> StepResult:
        """Step every env; an env that finishes resets with ``next_seeds[i]``.

        Envs where ``active`` is False are not stepped (rollouts that ran out of episodes
        to start leave envs idle); their entries in the result are zeros.
        """
        next_seeds = np.full(self.n_envs, NO_SEED) if next_seeds is None else np.asarray(next_seeds)
        active = np.ones(self.n_envs, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        for remote, part in zip(self._remotes, self._slices[1:]):
            remote.send(("step", actions[part], next_seeds[part], active[part]))
        first = self._slices[0]
        parts = [self._local.step(actions[first], next_seeds[first], active[first])]
        parts += [remote.recv() for remote in self._remotes]
        return StepResult(*(np.concatenate(column) for column in zip(*parts)))

    def close(self) -> None:
        if self._local is not None:
            self._local.close()
        for remote in self._remotes:
            try:
                remote.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for process in self._processes:
            process.join(timeout=5)
            if process.is_alive():
                process.terminate()
        self._remotes, self._processes, self._local = [], [], None

    def __enter__(self) -> "VecEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
