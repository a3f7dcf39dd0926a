"""Episodes as an MCAP log, to replay a pool in Foxglove (or any MCAP viewer).

Layout. One file holds any number of episodes laid end to end in time: step ``t`` of an
episode is logged at ``start + t * dt`` (nanoseconds) and the next episode starts one ``dt``
after the last observation of the previous one, so playback runs at the env's own rate
and episodes never overlap. Four channels, one JSON message per step each:

* ``/observation`` (``mcap-observation`` schema): ``t = 0 .. T``; ``t = T`` is the last
  observation, so the log carries the ``T + 1`` observations of an :class:`Episode`;
* ``/action`` (``mcap-action``): ``t = 0 .. T - 1``, logged with the observation it was
  taken in;
* ``/reward`` (``mcap-reward``): reward, terminated and truncated of step ``t``;
* ``/episode`` (``mcap-episode``): one message per episode, at its last observation:
  seed, tier, demonstrator, length and return.

On request (:class:`~vpil_data.formats.mcap_scene.McapScene`) two more, for Foxglove to draw
the robot: ``/tf`` (``foxglove.FrameTransform``), every body's pose at every step, and
``/camera`` (``foxglove.CompressedImage``), rendered frames; :mod:`~vpil_data.formats.mcap_scene`
describes them.

Why this layout: Foxglove decodes channels whose schema encoding is ``jsonschema`` and
message encoding ``json`` without plugins, and plots any numeric field
(``/observation.observation[3]``) against log time. The schema documents registered are
the files of ``vpil_schemas`` byte for byte, the single source of truth. Floats are written
with ``repr`` precision, so float64 observations and float32 actions read back exactly.
A metadata record ``vpil`` carries the env id and the caller's metadata. The file has the
usual summary section (statistics, chunk indexes), which :func:`summarise` reads instead
of the messages.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, nullcontext
from datetime import datetime, timezone
from importlib.resources import files
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

import vpil_data
import vpil_schemas
from vpil_data.envs.replay import Replay
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats import mcap_scene
from vpil_data.formats.episode import Episode
from vpil_data.formats.mcap_scene import McapScene

TOPICS: dict[str, str] = {
    "/observation": "mcap-observation",
    "/action": "mcap-action",
    "/reward": "mcap-reward",
    "/episode": "mcap-episode",
}
"""Topic -> name of its schema in ``vpil_schemas``."""

METADATA_NAME = "vpil"

_MAGIC = b"\x89MCAP0\r\n"
# Footer record: opcode, record length (20), summary_start, summary_offset_start, summary_crc.
_FOOTER = struct.Struct("<BQQQI")
# What a damaged file can make the mcap reader (or the JSON decoding after it) raise.
_CORRUPT: tuple[type[BaseException], ...] = (
    McapError, ValueError, KeyError, TypeError, IndexError, struct.error, EOFError,
    OSError, RuntimeError, StopIteration,
)
try:
    import zstandard

    _COMPRESSION = CompressionType.ZSTD
    _CORRUPT += (zstandard.ZstdError,)
except ImportError:  # pragma: no cover - mcap depends on lz4 and (optionally) zstandard
    try:
        import lz4.frame  # noqa: F401

        _COMPRESSION = CompressionType.LZ4
    except ImportError:
        _COMPRESSION = CompressionType.NONE


def write_episodes(
    path: Path,
    episodes: Iterable[Episode],
    *,
    env_id: str,
    dt: float,
    metadata: dict[str, str] | None = None,
    scene: McapScene | None = None,
    env: EnvSpec | None = None,
    progress: Callable[[int], None] | None = None,
) -> int:
    """
    Write episodes to a new MCAP file, atomically.

    The file is written next to ``path`` under a temporary name and renamed into place
    when complete, so ``path`` either does not exist or is a whole log; ``episodes`` is
    consumed lazily, one episode in memory at a time.

    :param path: the file to create; it must not exist.
    :param episodes: the episodes, logged in this order; ids must be distinct.
    :param env_id: the Gymnasium id of the env, stored in the ``vpil`` metadata record.
    :param dt: seconds between two steps (the env's control period), > 0.
    :param metadata: more string key-value pairs for the ``vpil`` metadata record.
    :param scene: body poses and rendered frames to add (:mod:`~vpil_data.formats.mcap_scene`);
        default none.
    :param env: the env the episodes were recorded in, needed with ``scene``'s poses or
        frames (its id must be ``env_id``); they are made by replaying each episode in it.
    :param progress: called with the number of episodes written so far, after each one.
    :return: the number of messages written.
    :raises InputError: for bad input, among it episodes of an env that cannot be replayed
        (before the file is created).
    """
    scene = scene or McapScene()
    if scene.drawn and (env is None or env.env_id != env_id):
        raise ValueError(f"poses and frames need the EnvSpec of {env_id} as env, got {env!r}")
    path = Path(path)
    if path.exists():
        raise InputError(f"{path}: already exists; refusing to overwrite it")
    if not (isinstance(dt, (int, float, np.floating)) and math.isfinite(dt) and dt * 1e9 >= 1):
        raise InputError(f"{path}: dt must be a positive number of seconds, got {dt!r}")
    if metadata and "env_id" in metadata:
        raise InputError(f"{path}: metadata key 'env_id' is reserved for the env_id argument")
    record = {"env_id": env_id, **(metadata or {})}
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in record.items()):
        raise InputError(f"{path}: metadata keys and values must be strings")
    # the replay opens before the file: an env that cannot be replayed leaves nothing behind
    with scene.replay(env) if scene.drawn else nullcontext() as replay:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            stream = tmp.open("xb")
        except FileNotFoundError:
            raise InputError(f"{path}: folder {path.parent} does not exist") from None
        except OSError as exc:
            raise InputError(f"{path}: cannot write it ({exc.strerror or exc})") from None
        try:
            with stream:
                count = _write(stream, episodes, path, step_ns=round(dt * 1e9), record=record,
                               scene=scene, replay=replay, stride=scene.stride(dt), progress=progress)
                stream.flush()
                os.fsync(stream.fileno())
            if path.exists():
                raise InputError(f"{path}: created by someone else while writing; not replaced")
            os.replace(tmp, path)
        except BaseException as exc:
            tmp.unlink(missing_ok=True)
            if isinstance(exc, OSError):  # a full disk, a folder made read-only meanwhile: bad input, nothing left
                raise InputError(f"{path}: cannot write it ({exc.strerror or exc})") from None
            raise
    return count


def _write(
    stream: IO[bytes], episodes: Iterable[Episode], path: Path, *, step_ns: int,
    record: dict[str, str], scene: McapScene, replay: Replay | None, stride: int,
    progress: Callable[[int], None] | None,
) -> int:
    writer = Writer(stream, compression=_COMPRESSION)
    writer.start(profile="", library=f"vpil {vpil_data.__version__}")
    channels: dict[str, int] = {}
    for topic, name in {**TOPICS, **scene.topics}.items():
        schema_id = writer.register_schema(
            name=vpil_schemas.load(name)["title"],
            encoding=SchemaEncoding.JSONSchema,
            data=schema_bytes(name),
        )
        channels[topic] = writer.register_channel(topic, MessageEncoding.JSON, schema_id)
    writer.add_metadata(METADATA_NAME, record)
    frames = mcap_scene.body_frames(replay.model) if replay is not None else []
    count, start, seen = 0, 0, set[int]()
    for done, episode in enumerate(episodes, start=1):
        obs, actions = _checked(episode, path, seen)
        steps = episode.length
        # the replay sets the sim to the state of each step in turn, so its poses and frames are the step's
        for t in replay.play(episode) if replay is not None else range(steps + 1):
            log_time = start + t * step_ns
            messages = list(_step_messages(episode, obs, actions, t))
            if replay is not None:
                messages += mcap_scene.step_messages(replay, scene, frames, t, log_time, stride)
            for topic, body in messages:
                data = json.dumps(body, allow_nan=False, separators=(",", ":"))
                writer.add_message(channels[topic], log_time=log_time, data=data.encode(),
                                   publish_time=log_time)
                count += 1
        start += (steps + 1) * step_ns
        if progress is not None:
            progress(done)
    writer.finish()
    return count


def _step_messages(episode: Episode, obs: np.ndarray, actions: np.ndarray, t: int
                   ) -> Iterator[tuple[str, dict[str, Any]]]:
    """The vpil messages of step ``t`` (``/observation``, then ``/action`` and ``/reward`` or ``/episode``)."""
    steps = episode.length
    head: dict[str, Any] = {"episode_id": int(episode.episode_id), "t": t}
    yield "/observation", {**head, "observation": obs[t].tolist()}
    if t < steps:
        yield "/action", {**head, "action": actions[t].tolist()}
        yield "/reward", {
            **head,
            "reward": float(episode.rewards[t]),
            "terminated": bool(episode.terminations[t]),
            "truncated": bool(episode.truncations[t]),
        }
    else:
        yield "/episode", {
            "episode_id": int(episode.episode_id),
            "seed": int(episode.seed),
            "tier": str(episode.tier),
            "demonstrator": str(episode.demonstrator),
            "length": steps,
            "return": episode.total_return,
        }


def _checked(episode: Episode, path: Path, seen: set[int]) -> tuple[np.ndarray, np.ndarray]:
    """The episode's observations (float64) and actions (float32), or InputError."""
    where = f"{path}: episode {episode.episode_id}"
    obs = np.asarray(episode.observations, dtype=np.float64)
    actions = np.asarray(episode.actions, dtype=np.float32)
    steps = actions.shape[0] if actions.ndim == 2 else -1
    vectors = [np.shape(episode.rewards), np.shape(episode.terminations),
               np.shape(episode.truncations)]
    if steps < 1 or obs.ndim != 2 or obs.shape[0] != steps + 1 or vectors != [(steps,)] * 3:
        raise InputError(
            f"{where}: expected T >= 1 steps, (T + 1, obs_dim) observations and (T,) "
            f"rewards/terminations/truncations; got observations {obs.shape}, "
            f"actions {actions.shape}, rewards/terminations/truncations {vectors}"
        )
    finite = [np.isfinite(obs).all(), np.isfinite(actions).all(),
              np.isfinite(np.asarray(episode.rewards, dtype=np.float64)).all()]
    if not all(finite):
        raise InputError(f"{where}: holds NaN or infinite values, which JSON cannot carry")
    if episode.episode_id in seen:
        raise InputError(f"{where}: episode id given twice")
    seen.add(episode.episode_id)
    return obs, actions


def schema_bytes(name: str) -> bytes:
    """
    The schema document ``<name>.schema.json`` of ``vpil_schemas``, byte for byte.

    :param name: schema name, e.g. ``mcap-observation``.
    :return: the file's bytes, as registered in the MCAP file.
    """
    return files(vpil_schemas).joinpath(f"{name}.schema.json").read_bytes()


@contextmanager
def _open(path: Path) -> Iterator[tuple[IO[bytes], SeekingReader]]:
    """Open an MCAP file after checking both magics and the footer (and summary CRC).

    Any error decoding the file inside the ``with`` block becomes an InputError naming it.
    """
    path = Path(path)
    try:
        stream = path.open("rb")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read it ({exc.strerror})") from None
    with stream:
        try:
            _check_ends(stream, path)
            stream.seek(0)
            bounded = _Bounded(stream)
            yield bounded, SeekingReader(bounded, validate_crcs=True)
        except InputError:
            raise
        except _CORRUPT as exc:
            raise InputError(
                f"{path}: corrupt MCAP file ({type(exc).__name__}: {exc})"
            ) from exc


class _Bounded:
    """The MCAP file as the reader sees it: a read never asks for more bytes than the file has
    left, so a record that declares 3 GiB in a small file is corrupt, not a MemoryError."""

    def __init__(self, stream: IO[bytes]) -> None:
        self._stream = stream
        self._size = os.fstat(stream.fileno()).st_size

    def read(self, size: int = -1) -> bytes:
        if size is not None and size > self._size - self._stream.tell():
            raise ValueError(f"a record declares {size:,} bytes where the file has {self._size - self._stream.tell():,} left")
        return self._stream.read(size)

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def _check_ends(stream: IO[bytes], path: Path) -> None:
    size = stream.seek(0, os.SEEK_END)
    stream.seek(0)
    if stream.read(len(_MAGIC)) != _MAGIC:
        raise InputError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    footer_start = size - len(_MAGIC) - _FOOTER.size
    if footer_start < len(_MAGIC):
        raise InputError(f"{path}: truncated MCAP file (only {size} bytes)")
    stream.seek(footer_start)
    tail = stream.read(_FOOTER.size + len(_MAGIC))
    opcode, length, summary_start, _, crc = _FOOTER.unpack(tail[: _FOOTER.size])
    if tail[_FOOTER.size:] != _MAGIC or opcode != Opcode.FOOTER or length != 20:
        raise InputError(f"{path}: truncated MCAP file (no footer at its end)")
    if summary_start > footer_start:
        raise InputError(f"{path}: corrupt MCAP file (footer points past itself)")
    if crc != 0:
        region_start = summary_start or footer_start
        stream.seek(region_start)
        if zlib.crc32(stream.read(size - 4 - len(_MAGIC) - region_start)) != crc:
            raise InputError(f"{path}: corrupt MCAP file (summary CRC mismatch)")


def summarise(path: Path) -> dict[str, Any]:
    """
    What ``mcap info`` prints about an MCAP file, as a dict.

    Reads only the summary section when the file has one with statistics; otherwise
    scans every record.

    :param path: the MCAP file.
    :return: ``file``, ``library``, ``profile``, ``messages``, ``start_ns``, ``end_ns``,
        ``start`` and ``end`` (ISO 8601, UTC), ``duration_s``, ``chunks``,
        ``compression`` (``{name: {"chunks", "compressed_bytes", "uncompressed_bytes"}}``),
        ``attachments``, ``metadata`` (``{record name: {key: value}}``) and ``channels``:
        a list of ``{"id", "topic", "schema", "schema_encoding", "message_encoding",
        "messages", "rate_hz"}`` where ``rate_hz`` is messages per second over the whole
        duration (None when the duration is zero).
    """
    with _open(path) as (stream, reader):
        header = reader.get_header()
        summary = reader.get_summary()
        if summary is not None and summary.statistics is not None:
            stats = summary.statistics
            schemas, channels = summary.schemas, summary.channels
            counts = dict(stats.channel_message_counts)
            messages = stats.message_count
            start, end = stats.message_start_time, stats.message_end_time
            chunks = [(i.compression, i.compressed_size, i.uncompressed_size)
                      for i in summary.chunk_indexes]
            chunk_count, attachments = stats.chunk_count, stats.attachment_count
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        else:
            schemas, channels, counts, chunks, metadata = {}, {}, {}, [], {}  # no summary
            messages, start, end, attachments = 0, 0, 0, 0
            stream.seek(0)
            for record in StreamReader(stream, emit_chunks=True, validate_crcs=True).records:
                records = [record]
                if isinstance(record, Chunk):
                    chunks.append(
                        (record.compression, len(record.data), record.uncompressed_size))
                    records = breakup_chunk(record, validate_crc=True)
                for r in records:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        counts[r.channel_id] = counts.get(r.channel_id, 0) + 1
                        start = r.log_time if messages == 0 else min(start, r.log_time)
                        end = max(end, r.log_time)
                        messages += 1
                    elif isinstance(r, Metadata):
                        metadata[r.name] = dict(r.metadata)
                    elif isinstance(r, Attachment):
                        attachments += 1
            chunk_count = len(chunks)
    duration_s = (end - start) / 1e9
    compression: dict[str, dict[str, int]] = {}
    for name, compressed, uncompressed in chunks:
        entry = compression.setdefault(
            name or "none", {"chunks": 0, "compressed_bytes": 0, "uncompressed_bytes": 0})
        entry["chunks"] += 1
        entry["compressed_bytes"] += compressed
        entry["uncompressed_bytes"] += uncompressed
    return {
        "file": str(path),
        "library": header.library,
        "profile": header.profile,
        "messages": messages,
        "start_ns": start,
        "end_ns": end,
        "start": _iso(start),
        "end": _iso(end),
        "duration_s": duration_s,
        "chunks": chunk_count,
        "compression": compression,
        "attachments": attachments,
        "metadata": metadata,
        "channels": [
            _channel_entry(channel, schemas.get(channel.schema_id), counts.get(channel.id, 0),
                           duration_s)
            for channel in sorted(channels.values(), key=lambda c: c.id)
        ],
    }


def _channel_entry(
    channel: Channel, schema: Schema | None, messages: int, duration_s: float
) -> dict[str, Any]:
    return {
        "id": channel.id,
        "topic": channel.topic,
        "schema": schema.name if schema else "",
        "schema_encoding": schema.encoding if schema else "",
        "message_encoding": channel.message_encoding,
        "messages": messages,
        "rate_hz": messages / duration_s if duration_s > 0 else None,
    }


def _iso(ns: int) -> str:
    seconds, nanos = divmod(ns, 1_000_000_000)
    return f"{datetime.fromtimestamp(seconds, timezone.utc):%Y-%m-%dT%H:%M:%S}.{nanos:09d}Z"


def format_summary(summary: dict[str, Any]) -> str:
    """
    Render :func:`summarise`'s dict like ``mcap info``: aligned ``key: value`` lines, then
    one line per channel.

    :param summary: the dict :func:`summarise` returned.
    :return: the text, without a trailing newline.
    """
    compression = ", ".join(
        f"{name} [{c['chunks']}/{summary['chunks']} chunks] "
        f"[{_size(c['compressed_bytes'])}/{_size(c['uncompressed_bytes'])}"
        f"{_ratio(c['compressed_bytes'], c['uncompressed_bytes'])}]"
        for name, c in summary["compression"].items()
    ) or "none"
    metadata = len(summary["metadata"])
    names = f" ({', '.join(summary['metadata'])})" if metadata else ""
    rows = [
        ("file", summary["file"]),
        ("library", summary["library"]),
        ("profile", summary["profile"]),
        ("messages", str(summary["messages"])),
        ("duration", f"{summary['duration_s']:.9f}s"),
        ("start", f"{summary['start']} ({summary['start_ns'] / 1e9:.9f})"),
        ("end", f"{summary['end']} ({summary['end_ns'] / 1e9:.9f})"),
        ("chunks", str(summary["chunks"])),
        ("compression", compression),
        ("attachments", str(summary["attachments"])),
        ("metadata", f"{metadata}{names}"),
        ("channels", str(len(summary["channels"]))),
    ]
    width = max(len(key) for key, _ in rows) + 1
    lines = [f"{key + ':':<{width}} {value}".rstrip() for key, value in rows]
    channels = summary["channels"]
    if channels:
        topic_w = max(len(c["topic"]) for c in channels)
        count_w = max(len(str(c["messages"])) for c in channels)
        id_w = max(len(str(c["id"])) for c in channels) + 2
        for c in channels:
            rate = f"{c['rate_hz']:.2f} Hz" if c["rate_hz"] is not None else "- Hz"
            lines.append(
                f"  {'(' + str(c['id']) + ')':<{id_w}} {c['topic']:<{topic_w}}  "
                f"{c['messages']:>{count_w}} msgs ({rate}) : {c['schema']} "
                f"[{c['schema_encoding']}/{c['message_encoding']}]"
            )
    return "\n".join(lines)


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB"):
        if n < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024  # type: ignore[assignment]
    return f"{n:.2f} GiB"


def _ratio(compressed: int, uncompressed: int) -> str:
    return f" ({100 * (1 - compressed / uncompressed):.2f}%)" if uncompressed else ""


def read_episode(path: Path, episode_id: int) -> Episode:
    """
    Rebuild one episode from an MCAP log written by :func:`write_episodes`.

    Finds the episode's ``/episode`` message, then reads only the time window between the
    previous episode's end and its own (episodes are laid end to end in time).

    :param path: the MCAP file.
    :param episode_id: the id of the episode to read.
    :return: the episode, observations float64 and actions float32 as written.
    """
    with _open(path) as (_, reader):
        ends = [(m.log_time, json.loads(m.data))
                for _, _, m in reader.iter_messages(topics=["/episode"])]
        index = next((i for i, (_, doc) in enumerate(ends) if doc["episode_id"] == episode_id),
                     None)
        if index is None:
            raise InputError(
                f"{path}: no episode {episode_id} (the log holds {len(ends)} episodes)")
        end_ns, info = ends[index]
        steps: dict[str, dict[int, dict[str, Any]]] = {t: {} for t in TOPICS if t != "/episode"}
        for _, channel, message in reader.iter_messages(
            topics=list(steps),
            starting_after=ends[index - 1][0] if index > 0 else None,
            ending_at=end_ns,
        ):
            doc = json.loads(message.data)
            if doc["episode_id"] == episode_id:
                steps[channel.topic][doc["t"]] = doc
        length = int(info["length"])
        expected = {"/observation": length + 1, "/action": length, "/reward": length}
        for topic, n in expected.items():
            if sorted(steps[topic]) != list(range(n)):
                raise InputError(
                    f"{path}: episode {episode_id} is incomplete: {len(steps[topic])} "
                    f"{topic} messages where its length {length} needs {n}"
                )
        obs = np.array([steps["/observation"][t]["observation"] for t in range(length + 1)],
                       dtype=np.float64)
        actions = np.array([steps["/action"][t]["action"] for t in range(length)],
                           dtype=np.float32)
        rewards = [steps["/reward"][t] for t in range(length)]
        if obs.ndim != 2 or actions.ndim != 2:
            raise InputError(f"{path}: episode {episode_id} has ragged observations or actions")
        return Episode(
            episode_id=int(info["episode_id"]),
            seed=int(info["seed"]),
            tier=str(info["tier"]),
            demonstrator=str(info["demonstrator"]),
            observations=obs,
            actions=actions,
            rewards=np.array([r["reward"] for r in rewards], dtype=np.float64),
            terminations=np.array([r["terminated"] for r in rewards], dtype=bool),
            truncations=np.array([r["truncated"] for r in rewards], dtype=bool),
        )
