"""The robot in an MCAP log: body poses and rendered frames that Foxglove draws.

Two optional channels, made from each episode by putting a MuJoCo env into its recorded
states (:class:`~vpil_data.envs.replay.Replay`), both logged at the log time of the step's
``/observation`` message, which is also the ``timestamp`` they carry:

* ``/tf`` (``foxglove.FrameTransform``): at every step ``t = 0 .. T``, one message per MuJoCo
  body but the world body (id 0): ``parent_frame_id`` ``"world"``, ``child_frame_id`` the body's
  name (``body<id>`` for an unnamed one), ``translation`` its ``xpos`` and ``rotation`` its
  ``xquat``, reordered from MuJoCo's ``(w, x, y, z)`` to Foxglove's ``{x, y, z, w}``. Each body's
  pose is in the world frame, not its parent body's, so the frame tree is one level deep and
  a body's frame needs no other message to be placed.
* ``/camera`` (``foxglove.CompressedImage``): every ``stride``-th step (``t % stride == 0``), the
  state drawn by a camera that follows the robot, as a JPEG, ``frame_id`` ``"camera"``.

Why this layout: Foxglove's 3D panel builds its frame tree from every ``foxglove.FrameTransform``
message on any topic, so one ``/tf`` topic (ROS's name for it) carries all bodies and the
topic list stays short whatever the robot; the Image panel shows any ``foxglove.CompressedImage``
topic. Foxglove recognises both by their schema name with the ``jsonschema`` encoding and JSON
messages, where a ``bytes`` field is a base64 string (``"contentEncoding": "base64"`` in the
published schema). The schema documents are the published ones, stored in ``vpil_schemas`` as
``foxglove.FrameTransform.schema.json`` and ``foxglove.CompressedImage.schema.json`` and
registered byte for byte like vpil's own.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from PIL import Image

from vpil_data.envs.replay import Replay
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError

POSES_TOPIC = "/tf"
FRAMES_TOPIC = "/camera"
TOPICS: dict[str, str] = {POSES_TOPIC: "foxglove.FrameTransform", FRAMES_TOPIC: "foxglove.CompressedImage"}
"""Topic -> name of its schema in ``vpil_schemas`` (the Foxglove schema's own name)."""
MEANINGS: dict[str, str] = {
    POSES_TOPIC: "body poses, one message per MuJoCo body and step, world -> body (Foxglove's 3D panel)",
    FRAMES_TOPIC: "rendered frames, JPEG, a camera following the robot (Foxglove's Image panel)",
}
"""Topic -> what its messages are, for ``vpil inspect``."""
WORLD_FRAME = "world"
CAMERA_FRAME = "camera"
FRAME_RATE_HZ = 30.0
"""The frame rate the default stride aims at."""
JPEG_QUALITY = 85
MAX_FRAME_SIDE = 4096
"""Largest frame side in pixels (a sane bound far above what a viewer needs)."""


@dataclass(frozen=True)
class McapScene:
    """What an MCAP log carries besides the episodes' data, so that Foxglove draws the robot.

    Attributes:
        poses: in the MCAP log (of collect and evaluate: with ``--mcap``), each step's body
            poses as ``foxglove.FrameTransform`` messages on ``/tf``, for Foxglove's 3D panel.
        frames: in the MCAP log (of collect and evaluate: with ``--mcap``), rendered frames as
            ``foxglove.CompressedImage`` JPEGs on ``/camera``, for Foxglove's Image panel.
        frame_width: frame width in pixels (with ``--mcap-frames``).
        frame_height: frame height in pixels (with ``--mcap-frames``).
        frame_stride: a frame every this many steps (default: about 30 frames per second of the
            env's time, ``max(1, round(1 / (30 * dt)))``).
    """

    poses: bool = False
    frames: bool = False
    frame_width: int = 320
    frame_height: int = 240
    frame_stride: int | None = None

    @property
    def drawn(self) -> bool:
        """Whether the log carries any of these channels (and so needs a replayable env)."""
        return self.poses or self.frames

    @property
    def topics(self) -> dict[str, str]:
        """The channels these settings add: topic -> schema name."""
        return {topic: name for topic, name in TOPICS.items()
                if (self.poses if topic == POSES_TOPIC else self.frames)}

    def validate(self, logged: bool, log_option: str = "--mcap (the MCAP log it goes into)") -> None:
        """
        Refuse contradicting or out-of-range settings.

        :param logged: whether an MCAP log is written at all (``--mcap``).
        :param log_option: what a user gives to have it written, for the message.
        :raises InputError: naming the option at fault.
        """
        for flag, given in (("--mcap-poses", self.poses), ("--mcap-frames", self.frames)):
            if given and not logged:
                raise InputError(f"{flag} needs {log_option}")
        defaults = McapScene()
        for flag, name in (("--mcap-frame-width", "frame_width"), ("--mcap-frame-height", "frame_height"),
                           ("--mcap-frame-stride", "frame_stride")):
            if getattr(self, name) != getattr(defaults, name) and not self.frames:
                raise InputError(f"{flag} needs --mcap-frames")
        for flag, side in (("--mcap-frame-width", self.frame_width), ("--mcap-frame-height", self.frame_height)):
            if not 1 <= side <= MAX_FRAME_SIDE:
                raise InputError(f"{flag} must be 1 to {MAX_FRAME_SIDE} pixels, got {side}")
        if self.frame_stride is not None and self.frame_stride < 1:
            raise InputError(f"--mcap-frame-stride must be positive, got {self.frame_stride}")

    def stride(self, dt: float) -> int:
        """
        Steps between two logged frames.

        :param dt: seconds between two env steps.
        :return: ``frame_stride`` when set, else ``max(1, round(1 / (30 * dt)))``: Hopper's
            0.008 s gives 4 (31 frames per second), HalfCheetah's 0.05 s gives 1 (20).
        """
        return self.frame_stride if self.frame_stride is not None else frame_stride(dt)

    def replay(self, spec: EnvSpec) -> Replay:
        """
        A :class:`Replay` of ``spec`` that renders at the frame size when frames are asked for.

        :param spec: the env the episodes were recorded in.
        :raises InputError: for an env Replay refuses (its observation does not hold its state).
        """
        return Replay(spec, self.frame_width, self.frame_height) if self.frames else Replay(spec)

    def check(self, spec: EnvSpec) -> None:
        """
        Raise now, before any long work, what writing these channels for ``spec`` would raise.

        Opens (and closes) the replay, and with it the renderer, so a refused env fails here.

        :param spec: the env the episodes are recorded in.
        :raises InputError: for an env Replay refuses.
        """
        if self.drawn:
            self.replay(spec).close()


def body_frames(model: mujoco.MjModel) -> list[str]:
    """
    The ``child_frame_id`` of every body of ``model`` but the world body (index ``i`` is body ``i + 1``).

    :param model: the MuJoCo model.
    :return: each body's name, ``body<id>`` for an unnamed one.
    """
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}" for i in range(1, model.nbody)]


def step_messages(replay: Replay, scene: McapScene, frames: list[str], t: int, log_time: int,
                  stride: int) -> Iterator[tuple[str, dict[str, Any]]]:
    """
    The ``/tf`` and ``/camera`` messages of the state the replay holds, step ``t`` of an episode.

    :param replay: the replay, set to the step's state (by :meth:`Replay.play`).
    :param scene: which channels to make.
    :param frames: the bodies' frame names, :func:`body_frames` of the replay's model.
    :param t: the step within the episode.
    :param log_time: the step's log time in nanoseconds, also the messages' ``timestamp``.
    :param stride: steps between two frames (:meth:`McapScene.stride`).
    :return: ``(topic, message)`` pairs, the messages as JSON-ready dicts.
    """
    sec, nsec = divmod(log_time, 1_000_000_000)
    timestamp = {"sec": sec, "nsec": nsec}
    if scene.poses:
        positions, rotations = replay.data.xpos.tolist(), replay.data.xquat.tolist()
        for body, child in enumerate(frames, start=1):
            (x, y, z), (qw, qx, qy, qz) = positions[body], rotations[body]
            yield POSES_TOPIC, {"timestamp": timestamp, "parent_frame_id": WORLD_FRAME, "child_frame_id": child,
                                "translation": {"x": x, "y": y, "z": z},
                                "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}
    if scene.frames and t % stride == 0:
        yield FRAMES_TOPIC, {"timestamp": timestamp, "frame_id": CAMERA_FRAME, "format": "jpeg",
                             "data": base64.b64encode(jpeg(replay.frame())).decode("ascii")}


def frame_stride(dt: float, fps: float = FRAME_RATE_HZ) -> int:
    """
    Steps between two drawn frames for about ``fps`` frames per second of the env's time.

    The one rule for every drawn episode (these logs and the labelling page's frames).

    :param dt: seconds between two env steps.
    :return: the whole number of steps nearest to ``1 / (fps * dt)``, at least 1.
    """
    return max(1, round(1 / (fps * dt)))


def jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """
    An RGB image as JPEG bytes (Pillow's encoder), for every drawn episode.

    :param image: ``(height, width, 3)`` uint8 array.
    :param quality: Pillow's JPEG quality, 1-95.
    :return: the JPEG file's bytes.
    """
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()
