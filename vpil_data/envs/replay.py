"""Put a MuJoCo env back into the states of a recorded episode, to draw it or read its body poses.

A pool keeps observations, not simulator states, and replaying its actions from the reset
seed does not reproduce the episode: the stored actions are float32 copies of what the env
executed, and after a few hundred Hopper steps the rounding has grown into a different
gait (measured: 1e-5 after 360 steps, 9 to 13 after 1,000). So :class:`Replay` forces the
recorded state instead. In gymnasium's locomotion envs the observation is
``qpos[k:]`` followed by ``qvel`` (``k`` positions, the root's x and for some y, are left
out so that the policy cannot see where it is). Each step the known part of the state is
copied from the observation; the left-out root position comes from the reset (the episode's
recorded seed, checked against its first observation) and then from one simulated step
per env step with the recorded action. The dynamics do not depend on the root's x, so its
error is one step's float32 action rounding per step, not a diverging trajectory. Velocities
that Hopper and Walker2d clip at ±10 in the observation are the one other source of error;
positions are exact.

Usage::

    with Replay(EnvSpec("Hopper-v5"), width=320, height=240) as replay:
        for t in replay.play(episode):      # the sim now holds the state of observation t
            image = replay.frame()          # (240, 320, 3) uint8, a camera following the robot
            poses = replay.data.xpos, replay.data.xquat
"""

from __future__ import annotations

from collections.abc import Iterator
from types import TracebackType
from typing import Protocol

import mujoco
import numpy as np

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError


class RecordedEpisode(Protocol):
    """What a replay reads of an episode (a :class:`vpil_data.formats.episode.Episode` has it).

    Structural, so that the formats that write episodes can replay them (the MCAP log's
    body poses and frames) without this floor importing theirs.
    """

    episode_id: int
    seed: int
    observations: np.ndarray
    actions: np.ndarray

# How many leading qpos entries each env leaves out of its observation when
# exclude_current_positions_from_observation is on (gymnasium v5's defaults).
_EXCLUDED_POSITIONS = {"HopperEnv": 1, "Walker2dEnv": 1, "HalfCheetahEnv": 1, "SwimmerEnv": 2, "AntEnv": 2,
                       "HumanoidEnv": 2, "HumanoidStandupEnv": 2, "InvertedPendulumEnv": 0}
FIRST_OBSERVATION_TOLERANCE = 1e-9
"""How far the reset's observation may be from an episode's first one (float64 round trips)."""


class Replay:
    """An env of ``spec`` that can be set to every state of a recorded episode.

    :param spec: the env the episodes were recorded in (a pool's ``env``).
    :param width: image width in pixels for :meth:`frame`; leave ``None`` to not render.
    :param height: image height in pixels for :meth:`frame`.
    :raises InputError: for an env whose observation does not hold its state.
    """

    def __init__(self, spec: EnvSpec, width: int | None = None, height: int | None = None) -> None:
        self.env = spec.make()
        try:
            self._open(spec, width, height)
        except BaseException:
            self.env.close()
            raise

    def _open(self, spec: EnvSpec, width: int | None, height: int | None) -> None:
        unwrapped = self.env.unwrapped
        kind = type(unwrapped).__name__
        if kind not in _EXCLUDED_POSITIONS:
            raise InputError(f"cannot replay {spec.env_id} episodes: its observation does not hold its state "
                             f"(replayable: {', '.join(sorted(n.removesuffix('Env') for n in _EXCLUDED_POSITIONS))})")
        self.spec = spec
        self.model: mujoco.MjModel = unwrapped.model
        self.data: mujoco.MjData = unwrapped.data
        self.frame_skip = int(unwrapped.frame_skip)
        excluded = _EXCLUDED_POSITIONS[kind] if getattr(unwrapped, "_exclude_current_positions_from_observation", False) else 0
        self.excluded = excluded
        self.renderer: mujoco.Renderer | None = None
        if width is not None:
            width, height = int(width), int(height or width)
            # the offscreen buffer is the model's (640x480 in gymnasium's XMLs); the renderer cannot draw past it
            visual = self.model.vis.global_
            visual.offwidth, visual.offheight = max(visual.offwidth, width), max(visual.offheight, height)
            try:
                self.renderer = mujoco.Renderer(self.model, height, width)
            except (mujoco.FatalError, RuntimeError, ValueError) as error:
                raise InputError(f"cannot draw {spec.env_id} offscreen ({str(error).splitlines()[0]}); on a machine "
                                 "without a display set MUJOCO_GL=egl (or osmesa)") from None
            # Shadows and reflections cost 6x the rest of a frame on a software GL (Mesa's
            # llvmpipe, measured: 133 ms against 20 ms at 320x240) and say nothing about the gait.
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            self.camera = _tracking_camera(self.model, getattr(unwrapped.mujoco_renderer, "default_cam_config", None))

    # -- the states of an episode -------------------------------------------------------
    def play(self, episode: RecordedEpisode) -> Iterator[int]:
        """Set the sim to the state of each observation ``t = 0 … T`` in turn, yielding ``t``.

        :raises InputError: when the env's reset with the episode's seed does not give its first
            observation (a pool recorded in another env, or damaged data).
        """
        nq, nv, k = self.model.nq, self.model.nv, self.excluded
        observations = np.asarray(episode.observations, dtype=np.float64)
        if observations.ndim != 2 or observations.shape[1] < nq - k + nv:
            raise InputError(f"episode {episode.episode_id}: observations of width {observations.shape[-1]} "
                             f"cannot hold {self.spec.env_id}'s state ({nq - k} positions and {nv} velocities)")
        first, _ = self.env.reset(seed=int(episode.seed))
        if first.shape != observations[0].shape or np.abs(first - observations[0]).max() > FIRST_OBSERVATION_TOLERANCE:
            raise InputError(f"episode {episode.episode_id} does not start where {self.spec.env_id} resets with its "
                             f"seed {episode.seed}: recorded in another env or damaged")
        root = self.data.qpos[:k].copy()
        low, high = self.model.actuator_ctrlrange.T if self.model.nu else (None, None)
        for t in range(len(observations)):
            self._set(root, observations[t])
            yield t
            if k and t < len(episode.actions):
                # one env step from the recorded state, only to move the left-out root position
                self.data.ctrl[:] = np.clip(episode.actions[t], low, high)
                mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
                root = self.data.qpos[:k].copy()

    def _set(self, root: np.ndarray, observation: np.ndarray) -> None:
        nq, nv, k = self.model.nq, self.model.nv, self.excluded
        self.data.qpos[:k] = root
        self.data.qpos[k:] = observation[:nq - k]
        self.data.qvel[:] = observation[nq - k:nq - k + nv]
        mujoco.mj_forward(self.model, self.data)

    def frame(self) -> np.ndarray:
        """The current state drawn by a camera that follows the robot, ``(height, width, 3)`` uint8."""
        if self.renderer is None:
            raise ValueError("this Replay was opened without a width; it does not render")
        self.renderer.update_scene(self.data, camera=self.camera)
        return self.renderer.render()

    # -- lifetime ------------------------------------------------------------------------
    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
        self.env.close()

    def __enter__(self) -> "Replay":
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        self.close()


def _tracking_camera(model: mujoco.MjModel, config: dict | None) -> mujoco.MjvCamera:
    """A camera that follows the env's tracked body, at the env's own distance and angles.

    gymnasium's ``rgb_array`` keeps its camera free (fixed ``lookat``), so a hopper walks out
    of the picture after a few metres; the same settings on a tracking camera keep it framed.
    """
    camera = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, camera)
    config = dict(config or {})
    camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    camera.trackbodyid = int(config.pop("trackbodyid", 1 if model.nbody > 1 else 0))
    for key, value in config.items():
        if key in ("distance", "elevation", "azimuth"):
            setattr(camera, key, float(value))
    return camera
