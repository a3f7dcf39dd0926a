"""MCAP logs: round trip, summary, schemas, damaged files, atomic writes."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

import vpil_data
import vpil_schemas
from vpil_data.errors import InputError
from vpil_data.formats import mcap_log
from vpil_data.formats.episode import Episode
from vpil_data.formats.mcap_log import (
    TOPICS,
    format_summary,
    read_episode,
    summarise,
    write_episodes,
)

DT = 0.008
STEP_NS = 8_000_000
LENGTHS = [1, 7, 1200, 900, 40]  # long enough for the log to span several 1 MiB chunks
OBS_DIM, ACT_DIM = 17, 6


def make_episode(rng: np.random.Generator, episode_id: int, length: int) -> Episode:
    terminated = rng.random() < 0.5
    terminations = np.zeros(length, dtype=bool)
    truncations = np.zeros(length, dtype=bool)
    (terminations if terminated else truncations)[-1] = True
    return Episode(
        episode_id=episode_id,
        seed=1000 + episode_id,
        tier="expert" if episode_id % 2 else "non-expert-1",
        demonstrator=f"step-{4096 * (episode_id + 1)}",
        observations=rng.normal(scale=10.0, size=(length + 1, OBS_DIM)),
        actions=rng.uniform(-1, 1, size=(length, ACT_DIM)).astype(np.float32),
        rewards=rng.normal(size=length),
        terminations=terminations,
        truncations=truncations,
    )


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    rng = np.random.default_rng(12345)
    # ids not in order, to check lookups go by id and not by position
    return [make_episode(rng, episode_id, n) for episode_id, n in zip([3, 0, 7, 1, 2], LENGTHS)]


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory, episodes: list[Episode]) -> Path:
    path = tmp_path_factory.mktemp("mcap") / "pool.mcap"
    count = write_episodes(path, iter(episodes), env_id="Hopper-v5", dt=DT,
                           metadata={"pool": "pool/hopper@v1"})
    assert count == sum(3 * n + 2 for n in LENGTHS)
    return path


def test_round_trip_is_exact(log: Path, episodes: list[Episode]) -> None:
    for episode in episodes:
        back = read_episode(log, episode.episode_id)
        assert (back.episode_id, back.seed, back.tier, back.demonstrator) == (
            episode.episode_id, episode.seed, episode.tier, episode.demonstrator)
        assert back.observations.dtype == np.float64 and back.actions.dtype == np.float32
        assert back.rewards.dtype == np.float64
        assert back.terminations.dtype == bool and back.truncations.dtype == bool
        np.testing.assert_array_equal(back.observations, episode.observations)
        np.testing.assert_array_equal(back.actions, episode.actions)
        np.testing.assert_array_equal(back.rewards, episode.rewards)
        np.testing.assert_array_equal(back.terminations, episode.terminations)
        np.testing.assert_array_equal(back.truncations, episode.truncations)


def test_missing_episode_id(log: Path) -> None:
    with pytest.raises(InputError, match=r"pool\.mcap.*no episode 42"):
        read_episode(log, 42)


def test_summary(log: Path, episodes: list[Episode], monkeypatch: pytest.MonkeyPatch) -> None:
    # the summary section suffices: reading any message or scanning the file is a failure
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("summarise read past the summary section")

    monkeypatch.setattr(mcap_log.SeekingReader, "iter_messages", refuse)
    monkeypatch.setattr(mcap_log, "StreamReader", refuse)
    summary = summarise(log)

    steps = sum(LENGTHS)
    end_ns = (sum(n + 1 for n in LENGTHS) - 1) * STEP_NS
    duration_s = end_ns / 1e9
    assert summary["library"] == f"vpil {vpil_data.__version__}"
    assert summary["profile"] == ""
    assert summary["messages"] == 3 * steps + 2 * len(LENGTHS)
    assert (summary["start_ns"], summary["end_ns"]) == (0, end_ns)
    assert summary["start"] == "1970-01-01T00:00:00.000000000Z"
    assert summary["end"] == f"1970-01-01T00:00:{end_ns // 10**9:02d}.{end_ns % 10**9:09d}Z"
    assert summary["duration_s"] == pytest.approx(duration_s)
    assert summary["chunks"] >= 2
    assert set(summary["compression"]) <= {"zstd", "lz4"}
    assert sum(c["chunks"] for c in summary["compression"].values()) == summary["chunks"]
    assert summary["metadata"] == {"vpil": {"env_id": "Hopper-v5", "pool": "pool/hopper@v1"}}
    expected = {
        "/observation": ("vpil.Observation", steps + len(LENGTHS)),
        "/action": ("vpil.Action", steps),
        "/reward": ("vpil.Reward", steps),
        "/episode": ("vpil.Episode", len(LENGTHS)),
    }
    assert [c["topic"] for c in summary["channels"]] == list(expected)
    for channel in summary["channels"]:
        schema, count = expected[channel["topic"]]
        assert (channel["schema"], channel["messages"]) == (schema, count)
        assert (channel["schema_encoding"], channel["message_encoding"]) == ("jsonschema", "json")
        assert channel["rate_hz"] == pytest.approx(count / duration_s)


def test_summary_without_summary_section(tmp_path: Path, log: Path) -> None:
    # the same records rewritten with no summary section: summarise scans the file instead
    bare = tmp_path / "bare.mcap"
    with log.open("rb") as source, bare.open("wb") as stream:
        reader = make_reader(source)
        writer = Writer(stream, compression=CompressionType.LZ4, index_types=IndexType.NONE,
                        repeat_channels=False, repeat_schemas=False, use_statistics=False,
                        use_summary_offsets=False)
        writer.start(profile="", library=reader.get_header().library)
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            writer.register_schema(schema.name, schema.encoding, schema.data)
        for channel in summary.channels.values():
            writer.register_channel(channel.topic, channel.message_encoding, channel.schema_id)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, record.metadata)
        for _, _, message in reader.iter_messages(log_time_order=False):
            writer.add_message(message.channel_id, message.log_time, message.data,
                               message.publish_time)
        writer.finish()
    with_summary, scanned = summarise(log), summarise(bare)
    assert set(scanned["compression"]) == {"lz4"}
    for key in ("library", "profile", "messages", "start_ns", "end_ns", "metadata", "channels"):
        assert scanned[key] == with_summary[key], key


def test_format_summary(log: Path) -> None:
    summary = summarise(log)
    text = format_summary(summary)
    lines = text.splitlines()
    keys = [line.split(":", 1) for line in lines if not line.startswith(" ")]
    assert {key for key, _ in keys} >= {
        "library", "profile", "messages", "duration", "start", "end", "compression", "chunks",
        "channels"}
    # the values start in one column
    assert len({len(key) + 1 + len(rest) - len(rest.lstrip()) for key, rest in keys
                if rest.strip()}) == 1
    assert f"messages:    {summary['messages']}" in text
    channel_lines = [line for line in lines if line.startswith(" ")]
    assert len(channel_lines) == 4
    for line, channel in zip(channel_lines, summary["channels"]):
        assert channel["topic"] in line and f"{channel['messages']} msgs" in line
        assert f"{channel['rate_hz']:.2f} Hz" in line and channel["schema"] in line


def test_messages_match_their_schemas_and_time_layout(log: Path) -> None:
    validators = {topic: jsonschema.Draft202012Validator(vpil_schemas.load(name))
                  for topic, name in TOPICS.items()}
    with log.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            # the registered schema is the file of vpil_schemas, byte for byte
            assert schema.data == mcap_log.schema_bytes(TOPICS[channel.topic])
            assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json")
        start, current = 0, None
        for _, channel, message in reader.iter_messages():
            document = json.loads(message.data)
            validators[channel.topic].validate(document)
            if document["episode_id"] != current:  # episodes laid end to end, one dt apart
                assert channel.topic == "/observation" and document["t"] == 0
                current, start = document["episode_id"], message.log_time
            t = document["length"] if channel.topic == "/episode" else document["t"]
            assert message.log_time == message.publish_time == start + t * STEP_NS
    for name in TOPICS.values():
        jsonschema.Draft202012Validator.check_schema(vpil_schemas.load(name))


def test_truncated_file(tmp_path: Path, log: Path) -> None:
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=r"cut\.mcap: truncated"):
        summarise(cut)
    with pytest.raises(InputError, match=r"cut\.mcap: truncated"):
        read_episode(cut, 0)


def test_corrupt_chunk_and_summary(tmp_path: Path, log: Path) -> None:
    data = bytearray(log.read_bytes())
    with log.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunk = summary.chunk_indexes[-1]
    flipped = tmp_path / "flipped.mcap"
    position = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[position] ^= 0xFF
    flipped.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"flipped\.mcap: corrupt"):
        read_episode(flipped, 2)  # the last episode lies in the last chunk
    data[position] ^= 0xFF
    data[len(data) - 60] ^= 0xFF  # inside the summary section
    flipped.write_bytes(bytes(data))
    with pytest.raises(InputError, match=r"flipped\.mcap: corrupt"):
        summarise(flipped)


@pytest.mark.parametrize("content", [b"", b"episode,return\n0,1.5\n" * 50,
                                     mcap_log._MAGIC + bytes(200)])
def test_not_an_mcap_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notes.mcap"
    path.write_bytes(content)
    for read in (summarise, lambda p: read_episode(p, 0)):
        with pytest.raises(InputError, match=r"notes\.mcap: (not an MCAP|truncated)"):
            read(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"absent\.mcap: no such file"):
        summarise(tmp_path / "absent.mcap")


def test_overwrite_refused(tmp_path: Path, episodes: list[Episode]) -> None:
    path = tmp_path / "pool.mcap"
    write_episodes(path, episodes[:2], env_id="Hopper-v5", dt=DT)
    before = path.read_bytes()
    with pytest.raises(InputError, match=r"pool\.mcap: already exists"):
        write_episodes(path, episodes[2:], env_id="Hopper-v5", dt=DT)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pool.mcap"]


def test_failure_midway_leaves_nothing(tmp_path: Path, episodes: list[Episode]) -> None:
    def failing() -> Iterator[Episode]:
        yield from episodes[:3]
        raise RuntimeError("rollout crashed")

    path = tmp_path / "pool.mcap"
    with pytest.raises(RuntimeError, match="rollout crashed"):
        write_episodes(path, failing(), env_id="Hopper-v5", dt=DT)
    assert list(tmp_path.iterdir()) == []

    bad = make_episode(np.random.default_rng(0), 9, 5)
    bad.observations = bad.observations[:-1]  # T observations instead of T + 1
    with pytest.raises(InputError, match=r"pool\.mcap: episode 9: expected"):
        write_episodes(path, [episodes[0], bad], env_id="Hopper-v5", dt=DT)
    nan = make_episode(np.random.default_rng(0), 9, 5)
    nan.observations[2, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        write_episodes(path, [nan], env_id="Hopper-v5", dt=DT)
    with pytest.raises(InputError, match="given twice"):
        write_episodes(path, [episodes[0], episodes[0]], env_id="Hopper-v5", dt=DT)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("dt", [0.0, -0.01, float("nan"), float("inf")])
def test_bad_dt(tmp_path: Path, episodes: list[Episode], dt: float) -> None:
    with pytest.raises(InputError, match="dt must be"):
        write_episodes(tmp_path / "pool.mcap", episodes, env_id="Hopper-v5", dt=dt)


def test_missing_folder(tmp_path: Path, episodes: list[Episode]) -> None:
    with pytest.raises(InputError, match="does not exist"):
        write_episodes(tmp_path / "no" / "pool.mcap", episodes, env_id="Hopper-v5", dt=DT)
