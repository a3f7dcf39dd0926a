"""Rendered episodes for the labelling page: JPEG frame sequences, made once and cached.

Why frames and not a video file: the page plays two episodes side by side and a person
judges them against each other, so both must show the same step at the same moment, pause
on it together and change speed together. One clock in the page drawing decoded frames on
two canvases does that exactly; two ``<video>`` elements drift and seek to keyframes. JPEG
needs no codec beyond the browser's own and Pillow's.

A frames file (``schemas/label-frames.schema.json``) is the 8 bytes ``VPILFRM1``, a
little-endian uint32 header length, the JSON header (the pool's ref and manifest hash, the
episode, the settings, each frame's env step and byte range, the render time) and then
the JPEGs one after another. The page fetches it whole and slices it.

The cache lives in the store, beside the artifacts: ``cache/frames/<pool>/<version>/
<key>/episode-<id>.frames``, where ``key`` hashes the pool's manifest and the settings,
so a re-collected pool or another size never reads stale pictures. Files are written to a
temporary name and renamed; a file that does not parse is rendered again.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import struct
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import jsonschema
import mujoco
import numpy as np

import vpil_schemas
from vpil_data.artifacts.store import Store
from vpil_data.envs.replay import Replay
from vpil_data.errors import InputError
from vpil_data.formats import pool_hdf5
from vpil_data.formats.mcap_scene import frame_stride, jpeg
from vpil_data.kinds import Pool

MAGIC = b"VPILFRM1"
FORMAT = "vpil-label-frames/1"
PAGE_FIELDS = ("dt", "stride", "width", "height", "steps", "frames")
"""The header fields the page plays the frames by."""


@dataclass(frozen=True)
class FrameSettings:
    """How episodes are drawn for the page.

    Attributes:
        width, height: image size in pixels.
        fps: the frame rate aimed at; every ``stride``-th env step is drawn, the stride being
            the whole number of steps nearest to ``1 / (fps * dt)`` (Hopper, dt = 8 ms: every
            4th step, 31 fps; HalfCheetah, dt = 50 ms: every step, 20 fps).
        jpeg_quality: Pillow's JPEG quality (1-95).
    """

    width: int = 320
    height: int = 240
    fps: float = 30.0
    jpeg_quality: int = 80

    def validate(self) -> None:
        if not (16 <= self.width <= 1920 and 16 <= self.height <= 1080):
            raise InputError(f"--size must be between 16x16 and 1920x1080, got {self.width}x{self.height}")
        if not 1 <= self.fps <= 240:
            raise InputError(f"--fps must be between 1 and 240, got {self.fps}")
        if not 1 <= self.jpeg_quality <= 95:
            raise InputError(f"jpeg quality must be between 1 and 95, got {self.jpeg_quality}")

    def stride(self, dt: float) -> int:
        return frame_stride(dt, self.fps)


@dataclass(frozen=True)
class Frames:
    """One episode's frames: the header (as in the schema) and the file's bytes."""

    header: dict
    data: bytes

    @property
    def jpegs(self) -> list[bytes]:
        start = _body_start(self.data)
        return [self.data[start + offset:start + offset + length] for offset, length in self.header["frames"]]

    def for_page(self, **fields: object) -> bytes:
        """The same file with only what the page plays by (and ``fields``) in its header.

        The cached header names the pool, the episode and the render time; the page gets
        none of them, so nothing it receives tells one episode's tier from another's.
        """
        header = {key: self.header[key] for key in PAGE_FIELDS} | fields
        text = json.dumps(header, separators=(",", ":")).encode()
        return MAGIC + struct.pack("<I", len(text)) + text + self.data[_body_start(self.data):]


class FrameCache:
    """The rendered episodes of one pool, made on first use and kept in the store.

    :param store: where the cache lives (``store.root / "cache"``; a shipped pool's cache too).
    :param pool: the pool whose episodes are drawn.
    :param settings: image size, frame rate and quality.
    """

    def __init__(self, store: Store, pool: Pool, settings: FrameSettings = FrameSettings()) -> None:
        settings.validate()
        self.pool, self.settings = pool, settings
        self.dt = pool.env.describe().dt
        # MuJoCo's version too: another renderer draws other pictures from the same states
        key = hashlib.sha256(json.dumps([FORMAT, pool.manifest_sha256, asdict(settings), mujoco.__version__]).encode())
        key = key.hexdigest()[:16]
        self.folder = store.root / "cache" / "frames" / pool.name / str(pool.version) / key
        self._locks: dict[int, threading.Lock] = {}
        self._guard = threading.Lock()
        self.stopping = threading.Event()  # set by the server on shutdown: a render under way gives up

    def path(self, episode_id: int) -> Path:
        return self.folder / f"episode-{int(episode_id)}.frames"

    def get(self, episode_id: int) -> Frames:
        """The episode's frames, rendered now unless a valid cached file exists."""
        with self._guard:
            lock = self._locks.setdefault(int(episode_id), threading.Lock())
        with lock:  # two requests for one episode render it once
            frames = self._read(episode_id)
            if frames is None:
                frames = self._render(episode_id)
                self._write(episode_id, frames.data)
            return frames

    # -- rendering ------------------------------------------------------------------------
    def _render(self, episode_id: int) -> Frames:
        episode = pool_hdf5.read_episode(self.pool.trajectories_file, int(episode_id))
        stride = self.settings.stride(self.dt)
        start = time.perf_counter()
        jpegs, steps = [], []
        with Replay(self.pool.env, self.settings.width, self.settings.height) as replay:
            for t in replay.play(episode):
                if self.stopping.is_set():
                    raise RenderStopped(f"episode {episode_id}: the server is stopping")
                if t % stride == 0 or t == episode.length:
                    jpegs.append(jpeg(replay.frame(), self.settings.jpeg_quality))
                    steps.append(t)
        offsets = np.concatenate([[0], np.cumsum([len(j) for j in jpegs])[:-1]]).astype(int)
        header = {
            "format": FORMAT, "pool": self.pool.ref, "pool_manifest_sha256": self.pool.manifest_sha256,
            "episode": int(episode_id), "env_id": self.pool.env.env_id, "dt": self.dt, "stride": stride,
            "fps": 1.0 / (stride * self.dt), **{k: v for k, v in asdict(self.settings).items() if k != "fps"},
            "steps": steps, "frames": [[int(o), len(j)] for o, j in zip(offsets, jpegs)],
            "render_s": round(time.perf_counter() - start, 3),
        }
        text = json.dumps(header, separators=(",", ":")).encode()
        return Frames(header, MAGIC + struct.pack("<I", len(text)) + text + b"".join(jpegs))

    # -- the file -------------------------------------------------------------------------
    def _write(self, episode_id: int, data: bytes) -> None:
        path = self.path(episode_id)
        staged = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(staged, "xb") as stream:
                stream.write(data)
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(staged, path)
        except OSError as error:
            staged.unlink(missing_ok=True)
            raise InputError(f"cannot cache rendered frames in {path.parent}: {error.strerror or error}") from None

    def _read(self, episode_id: int) -> Frames | None:
        """A cached file that parses and matches this pool and these settings, or None."""
        try:
            data = self.path(episode_id).read_bytes()
        except OSError:
            return None
        try:
            header = parse_header(data)
        except ValueError:
            return None
        expected = {"pool_manifest_sha256": self.pool.manifest_sha256, "episode": int(episode_id),
                    "width": self.settings.width, "height": self.settings.height}
        if any(header.get(k) != v for k, v in expected.items()):
            return None
        return Frames(header, data)


class RenderStopped(RuntimeError):
    """A render given up because the server is stopping; nothing is cached."""


def parse_header(data: bytes) -> dict:
    """The header of a frames file, checked against its schema and the file's length.

    :raises ValueError: for anything that is not a whole frames file.
    """
    start = _body_start(data)
    try:
        header = json.loads(data[len(MAGIC) + 4:start])
        jsonschema.Draft202012Validator(vpil_schemas.load("label-frames")).validate(header)
    except (json.JSONDecodeError, UnicodeDecodeError, jsonschema.ValidationError) as error:
        raise ValueError(f"not a frames header: {error}") from None
    end = max((offset + length for offset, length in header["frames"]), default=0)
    if start + end != len(data) or len(header["steps"]) != len(header["frames"]):
        raise ValueError("frames file is truncated or its header does not match its frames")
    return header


def _body_start(data: bytes) -> int:
    if len(data) < len(MAGIC) + 4 or not data.startswith(MAGIC):
        raise ValueError("not a frames file")
    (length,) = struct.unpack("<I", data[len(MAGIC):len(MAGIC) + 4])
    return len(MAGIC) + 4 + length
