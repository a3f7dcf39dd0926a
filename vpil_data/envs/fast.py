"""Bit-exact, faster ``step`` for gymnasium's MuJoCo v5 locomotion envs.

Why this exists: on a small machine gymnasium's Python around ``mujoco.mj_step`` costs a
large share of every env step (``is_healthy`` builds ``state_vector()`` twice, ``np.clip``
and ``np.sum`` go through slow Python wrappers, info dicts are built and thrown away, and
two wrappers forward every call). Profiled on a 2-core box, ``Hopper-v5`` spends about
45% of ``env.step`` outside ``mj_step``. :class:`FastStepper` runs the same simulation
calls and recomputes observation, reward and flags with plain float arithmetic.

What "identical" means: every floating-point operation that gymnasium performs is
reproduced in the same order and at the same precision, including NumPy's float32
arithmetic for ``np.sum(np.square(action))`` on float32 actions (NumPy's pairwise
summation order and NEP 50 scalar promotion rules) and ``mujoco.mj_rnePostConstraint``
after ``mj_step`` (kept for every env, so ``data`` -- ``cfrc_ext`` included -- ends in
exactly the state gymnasium leaves it in). ``tests/test_fast_envs.py`` steps a gymnasium
env and a fast-stepped copy side by side and checks observations, rewards, flags, ``qpos``
and ``qvel`` bit for bit.

Usage::

    env = gymnasium.make("Hopper-v5", disable_env_checker=True)
    stepper = fast_stepper(env)          # None -> fall back to env.step
    obs = stepper.reset(seed=0)
    obs, reward, terminated, truncated = stepper.step(action)

Parameters (reward weights, ranges, ``frame_skip``, ``dt``, the time limit) are read from
the env when the stepper is built; don't change them afterwards, and don't interleave
``env.step`` with ``stepper.step`` within an episode (the stepper keeps its own
elapsed-step counter, reset by :meth:`FastStepper.reset`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.inverted_double_pendulum_v5 import InvertedDoublePendulumEnv
from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv
from gymnasium.error import ResetNeeded
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

try:  # the ufunc behind np.clip, without np.clip's ~4 us of Python dispatch
    from numpy._core.umath import clip as _clip_ufunc
except ImportError:  # pragma: no cover - NumPy < 2
    from numpy.core.umath import clip as _clip_ufunc  # type: ignore[no-redef]

__all__ = ["FastStepper", "fast_stepper"]

_F32 = np.dtype(np.float32)
_F64 = np.dtype(np.float64)
_mj_step = mujoco.mj_step
_mj_rne_post_constraint = mujoco.mj_rnePostConstraint
_isfinite = math.isfinite

# Wrappers that gymnasium.make adds and that don't change step results.
# (TimeLimit is handled explicitly; PassiveEnvChecker only checks the first step.)
_TRANSPARENT_WRAPPERS = (OrderEnforcing, PassiveEnvChecker)


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def _real(value: Any) -> float | None:
    """``float(value)`` if ``value`` is a real scalar that converts exactly, else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        return None
    as_float = float(value)
    if as_float != value and not math.isnan(as_float):
        return None  # e.g. an int beyond 2**53: NumPy and Python might round it differently
    return as_float


def _real_range(value: Any) -> tuple[float, float] | None:
    """A ``(low, high)`` pair of real scalars as floats, else None."""
    try:
        low, high = value
    except (TypeError, ValueError):
        return None
    low_f, high_f = _real(low), _real(high)
    if low_f is None or high_f is None:
        return None
    return low_f, high_f


def _pairwise_sum(values: Sequence[Any], start: int, n: int) -> Any:
    """NumPy's ``pairwise_sum`` (``loops_utils.h.src``) over ``values[start:start + n]``, n >= 1.

    Works on Python floats (float64) and on NumPy float32 scalars (float32 arithmetic).
    """
    if n < 8:
        total = values[start]
        for i in range(start + 1, start + n):
            total = total + values[i]
        return total
    if n <= 128:  # PW_BLOCKSIZE
        r = list(values[start : start + 8])
        i = start + 8
        stop = start + n - (n % 8)
        while i < stop:
            for j in range(8):
                r[j] = r[j] + values[i + j]
            i += 8
        total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < start + n:
            total = total + values[i]
            i += 1
        return total
    half = n // 2
    half -= half % 8
    return _pairwise_sum(values, start, half) + _pairwise_sum(values, start + half, n - half)


def _control_cost(weight: Any, weight_f: float, action: np.ndarray) -> float:
    """``weight * np.sum(np.square(action))`` (``*Env.control_cost``), bit-exact, as a float.

    :param weight: the env's ``_ctrl_cost_weight`` object, used as is so NumPy's scalar
        promotion (float32 action with a Python-float weight -> float32) is unchanged.
    :param weight_f: ``float(weight)``.
    :param action: the 1-D action passed to ``step``.
    :return: the control cost, converted exactly to a Python float.
    """
    dtype = action.dtype
    n = action.shape[0]
    if dtype is _F64:
        items = action.tolist()
        if n < 8:  # pairwise_sum's sequential branch, on Python floats (= float64)
            total = 0.0
            for x in items:
                total += x * x
        else:
            total = _pairwise_sum([x * x for x in items], 0, n)
        return weight_f * total  # np.float64 * any real scalar -> float64
    if dtype is _F32:
        # float32 arithmetic on NumPy scalars; indexing is cheaper than iterating
        if n < 8:
            x = action[0]
            total32 = x * x
            for i in range(1, n):
                x = action[i]
                total32 = total32 + x * x
        else:
            squares = []
            for i in range(n):
                x = action[i]
                squares.append(x * x)
            total32 = _pairwise_sum(squares, 0, n)
        return float(weight * total32)
    return float(weight * np.sum(np.square(action)))  # other dtypes: exactly gymnasium's code


def _all_between(low: float, high: float, values: list[float]) -> bool:
    """``np.all(np.logical_and(low < values, values < high))`` on a list of floats."""
    for x in values:
        if not low < x < high:
            return False
    return True


def _all_finite(values: list[float]) -> bool:
    """``np.isfinite(values).all()`` on a list of floats."""
    # A finite sum proves every term finite; otherwise check one by one (overflow).
    return _isfinite(sum(values)) or all(map(_isfinite, values))


def _unwrap(env: gymnasium.Env) -> tuple[Any, float] | None:
    """The unwrapped env and the TimeLimit's ``max_episode_steps`` (inf when none).

    :return: None when a wrapper other than TimeLimit / OrderEnforcing / PassiveEnvChecker
        (one that could change observations, rewards or flags) is present.
    """
    max_steps: float | None = None
    inner: Any = env
    while isinstance(inner, gymnasium.Wrapper):
        kind = type(inner)
        if kind is TimeLimit:
            if max_steps is not None:
                return None  # nested time limits: not worth modelling
            max_steps = inner._max_episode_steps
        elif kind not in _TRANSPARENT_WRAPPERS:
            return None
        inner = inner.env
    if max_steps is None:
        max_steps = math.inf
    elif isinstance(max_steps, (int, np.integer)) and not isinstance(max_steps, bool):
        max_steps = int(max_steps)  # a Python int, so `elapsed >= max_steps` is a bool
    else:
        return None
    return inner, max_steps


# ---------------------------------------------------------------------------
# Steppers
# ---------------------------------------------------------------------------


class FastStepper:
    """Steps one gymnasium MuJoCo env without its Python wrappers; identical results.

    Build it with :func:`fast_stepper`. Per-env subclasses implement :meth:`step`.

    :param env: the (wrapped) env returned by ``gymnasium.make``; resets go through it.
    :param unwrapped: ``env.unwrapped``, a supported :class:`MujocoEnv`.
    :param max_episode_steps: the TimeLimit wrapper's limit (``math.inf`` for none).
    """

    def __init__(self, env: gymnasium.Env, unwrapped: MujocoEnv, max_episode_steps: float) -> None:
        self.env = env
        self.unwrapped = unwrapped
        self.max_episode_steps = max_episode_steps
        self._model = unwrapped.model
        self._data = unwrapped.data
        # Views into mjData: created once, valid for the life of ``data``.
        self._qpos: np.ndarray = self._data.qpos
        self._qvel: np.ndarray = self._data.qvel
        self._ctrl: np.ndarray = self._data.ctrl
        self._frame_skip = int(unwrapped.frame_skip)
        self._dt = float(unwrapped.dt)  # MujocoEnv.dt
        self._action_shape = (int(self._model.nu),)
        self._elapsed: int | None = None  # None until reset (OrderEnforcing)

    @property
    def elapsed_steps(self) -> int | None:
        """Steps taken since the last :meth:`reset` (None before the first one)."""
        return self._elapsed

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Reset through the env's own ``reset`` (same RNG, same reset noise).

        :param seed: passed to ``env.reset(seed=seed)``.
        :return: the first observation.
        """
        obs, _info = self.env.reset(seed=seed)
        self._elapsed = 0  # TimeLimit.reset
        return obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """Advance one env step.

        :param action: an action inside the action space, shape ``(nu,)``.
        :return: ``(observation, reward, terminated, truncated)`` equal to what
            ``env.step(action)`` returns (without ``info``).
        """
        raise NotImplementedError

    def _simulate(self, action: Any) -> np.ndarray:
        """``MujocoEnv.do_simulation`` / ``_step_mujoco_simulation``; returns ``action`` as an array."""
        if self._elapsed is None:
            raise ResetNeeded("Cannot call env.step() before calling env.reset()")
        if type(action) is not np.ndarray:
            action = np.asarray(action)
        if action.shape != self._action_shape:
            raise ValueError(f"Action dimension mismatch. Expected {self._action_shape}, found {action.shape}")
        self._ctrl[:] = action
        _mj_step(self._model, self._data, self._frame_skip)
        _mj_rne_post_constraint(self._model, self._data)
        return action

    def _tick(self) -> bool:
        """``TimeLimit.step``: count the step; True (truncated) once the limit is reached."""
        self._elapsed += 1  # type: ignore[operator]
        return self._elapsed >= self.max_episode_steps  # type: ignore[operator]

    @classmethod
    def _build(cls, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> FastStepper | None:
        """The stepper, or None if ``unwrapped``'s configuration isn't handled."""
        raise NotImplementedError


class _ForwardStepper(FastStepper):
    """Shared set-up of the planar runners: forward weight, control cost, skipped qpos."""

    _skipped_qpos = 1  # how many leading qpos entries exclude_current_positions drops

    def __init__(self, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> None:
        super().__init__(env, unwrapped, max_episode_steps)
        self._forward_weight: float = _real(unwrapped._forward_reward_weight)  # type: ignore[assignment]
        self._ctrl_weight: Any = unwrapped._ctrl_cost_weight
        self._ctrl_weight_f: float = _real(unwrapped._ctrl_cost_weight)  # type: ignore[assignment]
        self._obs_start = self._skipped_qpos if unwrapped._exclude_current_positions_from_observation else 0

    @classmethod
    def _params_ok(cls, unwrapped: Any) -> bool:
        return (
            _real(unwrapped._forward_reward_weight) is not None
            and _real(unwrapped._ctrl_cost_weight) is not None
            and isinstance(unwrapped._exclude_current_positions_from_observation, (bool, np.bool_, int))
            and unwrapped.model.nq > cls._skipped_qpos
        )


class _HopperStepper(_ForwardStepper):
    """``HopperEnv.step`` (hopper_v5)."""

    _uses_state_range = True  # Walker2d has no healthy_state_range

    def __init__(self, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> None:
        super().__init__(env, unwrapped, max_episode_steps)
        self._healthy_reward: float = _real(unwrapped._healthy_reward)  # type: ignore[assignment]
        self._terminate = bool(unwrapped._terminate_when_unhealthy)
        self._state_range = _real_range(unwrapped._healthy_state_range) if self._uses_state_range else None
        self._z_range = _real_range(unwrapped._healthy_z_range)
        self._angle_range = _real_range(unwrapped._healthy_angle_range)

    @classmethod
    def _build(cls, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> FastStepper | None:
        ok = (
            cls._params_ok(unwrapped)
            and unwrapped.model.nq >= 3
            and _real(unwrapped._healthy_reward) is not None
            and (not cls._uses_state_range or _real_range(unwrapped._healthy_state_range) is not None)
            and _real_range(unwrapped._healthy_z_range) is not None
            and _real_range(unwrapped._healthy_angle_range) is not None
        )
        return cls(env, unwrapped, max_episode_steps) if ok else None

    def _healthy(self, q: list[float], v: list[float]) -> bool:
        """``HopperEnv.is_healthy``."""
        low_z, high_z = self._z_range  # type: ignore[misc]
        low_a, high_a = self._angle_range  # type: ignore[misc]
        low_s, high_s = self._state_range  # type: ignore[misc]
        return (
            low_z < q[1] < high_z
            and low_a < q[2] < high_a
            and _all_between(low_s, high_s, q[2:])  # state_vector()[2:] = qpos[2:] ++ qvel
            and _all_between(low_s, high_s, v)
        )

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """See :meth:`FastStepper.step`."""
        qpos = self._qpos
        x_before = qpos.item(0)
        action = self._simulate(action)
        q = qpos.tolist()
        v = self._qvel.tolist()
        x_velocity = (q[0] - x_before) / self._dt
        # _get_obs: qpos[1:] ++ clip(qvel, -10, 10)
        parts = q[self._obs_start :]
        parts += [10.0 if x > 10.0 else (-10.0 if x < -10.0 else x) for x in v]
        obs = np.array(parts)
        # _get_rew
        healthy = self._healthy(q, v)
        forward_reward = self._forward_weight * x_velocity
        rewards = forward_reward + healthy * self._healthy_reward
        reward = rewards - _control_cost(self._ctrl_weight, self._ctrl_weight_f, action)
        terminated = (not healthy) and self._terminate
        return obs, reward, terminated, self._tick()


class _Walker2dStepper(_HopperStepper):
    """``Walker2dEnv.step`` (walker2d_v5): Hopper's step, health from height and angle only."""

    _uses_state_range = False

    def _healthy(self, q: list[float], v: list[float]) -> bool:
        """``Walker2dEnv.is_healthy``."""
        low_z, high_z = self._z_range  # type: ignore[misc]
        low_a, high_a = self._angle_range  # type: ignore[misc]
        return low_z < q[1] < high_z and low_a < q[2] < high_a


class _HalfCheetahStepper(_ForwardStepper):
    """``HalfCheetahEnv.step`` (half_cheetah_v5)."""

    @classmethod
    def _build(cls, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> FastStepper | None:
        return cls(env, unwrapped, max_episode_steps) if cls._params_ok(unwrapped) else None

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """See :meth:`FastStepper.step`."""
        qpos = self._qpos
        x_before = qpos.item(0)
        action = self._simulate(action)
        q = qpos.tolist()
        x_velocity = (q[0] - x_before) / self._dt
        parts = q[self._obs_start :]  # _get_obs: qpos[1:] ++ qvel
        parts += self._qvel.tolist()
        obs = np.array(parts)
        forward_reward = self._forward_weight * x_velocity  # _get_rew
        reward = forward_reward - _control_cost(self._ctrl_weight, self._ctrl_weight_f, action)
        return obs, reward, False, self._tick()


class _SwimmerStepper(_HalfCheetahStepper):
    """``SwimmerEnv.step`` (swimmer_v5): HalfCheetah's arithmetic, two skipped qpos."""

    _skipped_qpos = 2


class _AntStepper(_ForwardStepper):
    """``AntEnv.step`` (ant_v5), including the contact forces in reward and observation."""

    _skipped_qpos = 2

    def __init__(self, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> None:
        super().__init__(env, unwrapped, max_episode_steps)
        data = self._data
        self._healthy_reward: float = _real(unwrapped._healthy_reward)  # type: ignore[assignment]
        self._terminate = bool(unwrapped._terminate_when_unhealthy)
        self._z_range = _real_range(unwrapped._healthy_z_range)
        self._force_range = _real_range(unwrapped._contact_force_range)
        self._contact_weight: float = _real(unwrapped._contact_cost_weight)  # type: ignore[assignment]
        self._main_xpos: np.ndarray = data.xpos[data.body(unwrapped._main_body).id]
        self._cfrc_ext: np.ndarray = data.cfrc_ext
        self._forces = np.empty_like(data.cfrc_ext)  # contact_forces, same shape and layout
        self._forces_sq = np.empty_like(data.cfrc_ext)
        self._with_forces = bool(unwrapped._include_cfrc_ext_in_observation)
        self._obs_parts: tuple[np.ndarray, ...] = (self._qpos[self._obs_start :], self._qvel)
        if self._with_forces:
            self._obs_parts += (self._forces[1:].reshape(-1),)  # a view: rows are contiguous

    @classmethod
    def _build(cls, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> FastStepper | None:
        try:
            unwrapped.data.body(unwrapped._main_body)
        except (KeyError, IndexError, TypeError, ValueError):
            return None
        ok = (
            cls._params_ok(unwrapped)
            and unwrapped.model.nq >= 3
            and _real(unwrapped._healthy_reward) is not None
            and _real(unwrapped._contact_cost_weight) is not None
            and _real_range(unwrapped._healthy_z_range) is not None
            and _real_range(unwrapped._contact_force_range) is not None
        )
        return cls(env, unwrapped, max_episode_steps) if ok else None

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """See :meth:`FastStepper.step`."""
        main_xpos = self._main_xpos
        x_before = main_xpos.item(0)
        action = self._simulate(action)
        x_velocity = (main_xpos.item(0) - x_before) / self._dt
        # contact_forces = np.clip(cfrc_ext, min, max)  (np.clip calls this ufunc)
        low_f, high_f = self._force_range  # type: ignore[misc]
        forces = _clip_ufunc(self._cfrc_ext, low_f, high_f, out=self._forces)
        obs = np.concatenate(self._obs_parts)  # _get_obs
        # is_healthy: isfinite(state_vector()).all() and min_z <= qpos[2] <= max_z
        q = self._qpos.tolist()
        low_z, high_z = self._z_range  # type: ignore[misc]
        healthy = _all_finite(q) and _all_finite(self._qvel.tolist()) and low_z <= q[2] <= high_z
        # _get_rew
        forward_reward = x_velocity * self._forward_weight
        rewards = forward_reward + healthy * self._healthy_reward
        ctrl_cost = _control_cost(self._ctrl_weight, self._ctrl_weight_f, action)
        contact_cost = self._contact_weight * float(np.add.reduce(np.square(forces, out=self._forces_sq), axis=None))
        reward = rewards - (ctrl_cost + contact_cost)
        terminated = (not healthy) and self._terminate
        return obs, reward, terminated, self._tick()


class _InvertedPendulumStepper(FastStepper):
    """``InvertedPendulumEnv.step`` (inverted_pendulum_v5)."""

    @classmethod
    def _build(cls, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> FastStepper | None:
        return cls(env, unwrapped, max_episode_steps) if unwrapped.model.nq >= 2 else None

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """See :meth:`FastStepper.step`."""
        self._simulate(action)
        parts = self._qpos.tolist()  # _get_obs: qpos ++ qvel
        parts += self._qvel.tolist()
        obs = np.array(parts)
        terminated = not _all_finite(parts) or abs(parts[1]) > 0.2
        return obs, float(not terminated), terminated, self._tick()


class _InvertedDoublePendulumStepper(FastStepper):
    """``InvertedDoublePendulumEnv.step`` (inverted_double_pendulum_v5).

    The reward is computed on NumPy float64 scalars exactly as gymnasium writes it
    (``x**2`` calls ``pow``); sines and cosines use ``np.sin``/``np.cos`` on the same views.
    """

    def __init__(self, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> None:
        super().__init__(env, unwrapped, max_episode_steps)
        self._healthy_reward = unwrapped._healthy_reward
        self._site_xpos0: np.ndarray = self._data.site_xpos[0]
        self._angles: np.ndarray = self._qpos[1:]
        self._qfrc_constraint: np.ndarray = self._data.qfrc_constraint

    @classmethod
    def _build(cls, env: gymnasium.Env, unwrapped: Any, max_episode_steps: float) -> FastStepper | None:
        model = unwrapped.model
        ok = model.nq >= 2 and model.nv >= 3 and model.nsite >= 1 and _real(unwrapped._healthy_reward) is not None
        return cls(env, unwrapped, max_episode_steps) if ok else None

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool]:
        """See :meth:`FastStepper.step`."""
        self._simulate(action)
        site = self._site_xpos0
        x = site[0]
        y = site[2]
        qvel = self._qvel
        # _get_obs: qpos[:1], sin(qpos[1:]), cos(qpos[1:]), clip(qvel), clip(qfrc_constraint)[:1]
        angles = self._angles
        parts = [self._qpos.item(0)]
        parts += np.sin(angles).tolist()
        parts += np.cos(angles).tolist()
        parts += [10.0 if c > 10.0 else (-10.0 if c < -10.0 else c) for c in qvel.tolist()]
        c = self._qfrc_constraint.item(0)
        parts.append(10.0 if c > 10.0 else (-10.0 if c < -10.0 else c))
        obs = np.array(parts)
        terminated = bool(y <= 1)
        # _get_rew
        v1 = qvel[1]
        v2 = qvel[2]
        dist_penalty = 0.01 * x**2 + (y - 2) ** 2
        vel_penalty = 1e-3 * v1**2 + 5e-3 * v2**2
        alive_bonus = self._healthy_reward * int(not terminated)
        reward = alive_bonus - dist_penalty - vel_penalty
        return obs, float(reward), terminated, self._tick()


_STEPPERS: dict[type, Callable[[gymnasium.Env, Any, float], FastStepper | None]] = {
    HopperEnv: _HopperStepper._build,
    Walker2dEnv: _Walker2dStepper._build,
    HalfCheetahEnv: _HalfCheetahStepper._build,
    SwimmerEnv: _SwimmerStepper._build,
    AntEnv: _AntStepper._build,
    InvertedPendulumEnv: _InvertedPendulumStepper._build,
    InvertedDoublePendulumEnv: _InvertedDoublePendulumStepper._build,
}


def fast_stepper(env: gymnasium.Env) -> FastStepper | None:
    """A FastStepper for env if its unwrapped class is one we support, else None.

    Supported (exact classes, not subclasses): Hopper-v5, Walker2d-v5, HalfCheetah-v5,
    Swimmer-v5, Ant-v5, InvertedPendulum-v5, InvertedDoublePendulum-v5, with any of their
    reward / termination / observation kwargs. None is returned -- callers then use
    ``env.step`` -- for any other env, for ``render_mode="human"`` (gymnasium renders
    inside ``step``), for wrappers other than TimeLimit / OrderEnforcing /
    PassiveEnvChecker, and for parameters that aren't real scalars (e.g. array ranges).

    :param env: an env from ``gymnasium.make(env_id, disable_env_checker=True, **kwargs)``.
    :return: the stepper, or None.
    """
    unwrapped = _unwrap(env)
    if unwrapped is None:
        return None
    base, max_episode_steps = unwrapped
    build = _STEPPERS.get(type(base))
    if build is None or getattr(base, "render_mode", None) == "human":
        return None
    return build(env, base, max_episode_steps)
