"""An environment as an id plus keyword arguments, checked once and recorded with versions.

Minari's users are bitten by env specs serialised as raw JSON that break across gymnasium
versions; vpil stores only the id, the kwargs and the versions of the packages that
define the dynamics.
"""

from __future__ import annotations

import importlib.metadata
import logging
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from vpil_data.errors import InputError

_mujoco_log = logging.getLogger("vpil.mujoco")
_mujoco_warnings_seen: set[str] = set()


def _log_mujoco_warning_once(text: str) -> None:
    if text not in _mujoco_warnings_seen:
        _mujoco_warnings_seen.add(text)
        _mujoco_log.warning("MuJoCo: %s", text)


def _route_mujoco_warnings() -> None:
    """Send MuJoCo's warnings to :mod:`logging`, each text once per process.

    MuJoCo's own handler prints every warning to standard output and appends it to
    ``MUJOCO_LOG.TXT`` in the working directory. HalfCheetah-v5's model warns (its deprecated
    ``settotalmass``) at every load, so each env made, in every worker, added two lines to the
    output and to a file the user never asked for. A handler someone else installed is kept.
    """
    import mujoco

    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_log_mujoco_warning_once)


@dataclass(frozen=True)
class EnvSpec:
    """A gymnasium env id and its ``gym.make`` keyword arguments.

    Attributes:
        env_id: a registered gymnasium id, e.g. ``"Hopper-v5"``.
        kwargs: extra ``gym.make`` arguments (sorted key/value pairs, so the spec is hashable).
    """

    env_id: str
    kwargs: tuple[tuple[str, Any], ...] = field(default=())

    def make(self) -> gym.Env:
        """Build the env; raise :class:`InputError` for an unknown id or a non-Box action space."""
        _route_mujoco_warnings()
        try:
            env = gym.make(self.env_id, disable_env_checker=True, **dict(self.kwargs))
        except gym.error.Error as error:
            raise InputError(f"unknown env id {self.env_id!r}: {str(error).splitlines()[0]}") from None
        except TypeError as error:
            raise InputError(f"bad kwargs for env {self.env_id!r}: {error}") from None
        if not isinstance(env.action_space, gym.spaces.Box):
            env.close()
            raise InputError(
                f"env {self.env_id!r} has a {type(env.action_space).__name__} action space; vpil needs a Box (continuous) one"
            )
        if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
            env.close()
            raise InputError(f"env {self.env_id!r} needs a flat Box observation space, got {env.observation_space}")
        return env

    def describe(self) -> "EnvInfo":
        env = self.make()
        try:
            return EnvInfo(
                obs_dim=int(env.observation_space.shape[0]),
                act_dim=int(env.action_space.shape[0]),
                action_low=np.asarray(env.action_space.low, dtype=np.float64),
                action_high=np.asarray(env.action_space.high, dtype=np.float64),
                max_episode_steps=env.spec.max_episode_steps if env.spec else None,
                dt=float(getattr(env.unwrapped, "dt", 1.0)),
            )
        finally:
            env.close()

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "EnvSpec":
        """The env of a stage config in a manifest (``env_id`` and ``env_kwargs``, as a dict or pairs)."""
        return cls(config["env_id"], tuple(sorted(dict(config.get("env_kwargs", {})).items())))


@dataclass(frozen=True)
class EnvInfo:
    obs_dim: int
    act_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    max_episode_steps: int | None
    dt: float  # seconds of simulated time per env step (1.0 when the env has no clock)


PHYSICS = ("mujoco", "gymnasium")
"""The packages whose version decides an episode's bytes: the same seed under another MuJoCo or
gymnasium may step to other states (scripts/setup.sh installs the versions the shipped
demonstrators were measured with, scripts/constraints.txt)."""


def physics_drift(recorded: dict[str, str]) -> dict[str, tuple[str, str]]:
    """The physics packages whose running version differs from ``recorded`` (a manifest's
    ``environment``): ``{package: (recorded, running)}``; empty when they agree or were not recorded."""
    running = environment_versions()
    return {p: (recorded[p], running.get(p, "none")) for p in PHYSICS if p in recorded and recorded[p] != running.get(p)}


def environment_versions() -> dict[str, str]:
    """Versions of the packages that define dynamics and numerics, for manifests."""
    versions = {}
    for package in ("gymnasium", "mujoco", "numpy", "torch", "h5py", "pyarrow"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            pass
    return versions


