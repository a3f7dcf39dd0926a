"""The pool HDF5 file: Minari's episode layout, round trip, byte reproducibility, errors."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from vpil_data.errors import InputError
from vpil_data.formats.episode import Episode
from vpil_data.formats.pool_hdf5 import (
    PoolWriter,
    episode_ids,
    iter_episodes,
    read_episode,
    read_transitions,
    summarise,
    write_pool,
)

OBS_DIM, ACT_DIM = 11, 3
FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")


def make_episodes(seed: int = 0, count: int = 7) -> list[Episode]:
    """Synthetic episodes of two tiers with varied lengths (one of T = 1), some terminated."""
    rng = np.random.default_rng(seed)
    episodes = []
    for eid in range(count):
        steps = 1 if eid == 3 else int(rng.integers(5, 60))
        terminated = bool(rng.integers(2))
        terminations = np.zeros(steps, dtype=bool)
        truncations = np.zeros(steps, dtype=bool)
        (terminations if terminated else truncations)[-1] = True
        episodes.append(Episode(
            episode_id=eid,
            seed=int(rng.integers(2**32)),
            tier="expert" if eid % 2 == 0 else "non-expert-1",
            demonstrator=f"step-{1000 * (eid % 2 + 1)}",
            observations=rng.normal(size=(steps + 1, OBS_DIM)).cumsum(axis=0),
            actions=rng.uniform(-1, 1, size=(steps, ACT_DIM)).astype(np.float32),
            rewards=rng.normal(1.0, 0.5, size=steps),
            terminations=terminations,
            truncations=truncations,
        ))
    return episodes


@pytest.fixture
def episodes() -> list[Episode]:
    return make_episodes()


@pytest.fixture
def pool(tmp_path: Path, episodes: list[Episode]) -> Path:
    path = tmp_path / "trajectories.h5"
    with PoolWriter(path) as writer:
        for episode in episodes:
            writer.add(episode)
    assert (writer.episodes, writer.total_steps) == (len(episodes), sum(e.length for e in episodes))
    return path


def assert_same(got: Episode, want: Episode) -> None:
    assert (got.episode_id, got.seed, got.tier, got.demonstrator) == (
        want.episode_id, want.seed, want.tier, want.demonstrator)
    for name in FIELDS:
        value = getattr(got, name)
        assert value.dtype == {"observations": np.float64, "actions": np.float32, "rewards": np.float64,
                               "terminations": np.bool_, "truncations": np.bool_}[name]
        np.testing.assert_array_equal(value, getattr(want, name))


def test_round_trip(pool: Path, episodes: list[Episode]) -> None:
    assert episode_ids(pool) == [e.episode_id for e in episodes]
    for want in episodes:
        assert_same(read_episode(pool, want.episode_id), want)
    got = list(iter_episodes(pool))
    assert len(got) == len(episodes)
    for g, want in zip(got, episodes):
        assert_same(g, want)


def test_minari_layout(pool: Path, episodes: list[Episode]) -> None:
    with h5py.File(pool, "r") as file:
        assert dict(file.attrs) == {}
        assert sorted(file.keys()) == sorted(f"episode_{e.episode_id}" for e in episodes)
        for episode in episodes:
            group = file[f"episode_{episode.episode_id}"]
            assert set(group.attrs) == {"id", "seed", "total_steps", "tier", "demonstrator"}
            for name in ("id", "seed", "total_steps"):
                assert group.attrs[name].dtype == np.int64
            assert group.attrs["id"] == episode.episode_id
            assert group.attrs["total_steps"] == episode.length
            assert group.attrs["seed"] == episode.seed
            for name in ("tier", "demonstrator"):  # fixed-length UTF-8, not variable-length
                stored = group.attrs.get_id(name).dtype
                assert stored.kind == "S" and h5py.check_string_dtype(stored).encoding == "utf-8"
                assert group.attrs[name].decode() == getattr(episode, name)
            assert isinstance(group["infos"], h5py.Group) and len(group["infos"]) == 0
            steps = episode.length
            shapes = {"observations": (steps + 1, OBS_DIM), "actions": (steps, ACT_DIM), "rewards": (steps,),
                      "terminations": (steps,), "truncations": (steps,)}
            for name, shape in shapes.items():
                dataset = group[name]
                assert dataset.shape == shape
                assert dataset.maxshape == (None, *shape[1:])
                assert dataset.chunks is not None and dataset.compression is None


def test_byte_reproducible(tmp_path: Path, pool: Path) -> None:
    again = tmp_path / "again.h5"
    write_pool(again, make_episodes())
    assert again.read_bytes() == pool.read_bytes()
    # and from another interpreter, with its own allocator state and clock
    other = tmp_path / "other.h5"
    code = ("import sys; sys.path.insert(0, sys.argv[2]); from test_pool_hdf5 import make_episodes; "
            "from vpil_data.formats.pool_hdf5 import write_pool; write_pool(sys.argv[1], make_episodes())")
    subprocess.run([sys.executable, "-c", code, str(other), str(Path(__file__).parent)], check=True)
    assert other.read_bytes() == pool.read_bytes()
    # different episodes give a different file
    changed = tmp_path / "changed.h5"
    write_pool(changed, make_episodes(seed=1))
    assert changed.read_bytes() != pool.read_bytes()


def test_read_transitions_alignment(pool: Path, episodes: list[Episode]) -> None:
    data = read_transitions(pool)
    total = sum(e.length for e in episodes)
    assert data["observations"].shape == (total, OBS_DIM) and data["observations"].dtype == np.float64
    assert data["actions"].shape == (total, ACT_DIM) and data["actions"].dtype == np.float32
    assert data["episode_ids"].dtype == np.int64 and data["steps"].dtype == np.int64
    for episode in episodes:
        rows = np.flatnonzero(data["episode_ids"] == episode.episode_id)
        assert rows.size == episode.length  # T rows: the last observation is left out
        np.testing.assert_array_equal(data["steps"][rows], np.arange(episode.length))
        # row k pairs observations[t] with actions[t] of the same step t
        np.testing.assert_array_equal(data["observations"][rows], episode.observations[:-1])
        np.testing.assert_array_equal(data["actions"][rows], episode.actions)


def test_read_transitions_selection(pool: Path, episodes: list[Episode]) -> None:
    data = read_transitions(pool, episode_ids=[5, 1, 5])
    lengths = [episodes[5].length, episodes[1].length, episodes[5].length]
    np.testing.assert_array_equal(data["episode_ids"], np.repeat([5, 1, 5], lengths))
    np.testing.assert_array_equal(data["steps"], np.concatenate([np.arange(n) for n in lengths]))
    np.testing.assert_array_equal(data["trajectories"], np.repeat([0, 1, 2], lengths))  # the two copies of 5 apart
    np.testing.assert_array_equal(
        data["observations"],
        np.concatenate([episodes[i].observations[:-1] for i in (5, 1, 5)]))
    empty = read_transitions(pool, episode_ids=[])
    assert empty["observations"].shape[0] == empty["actions"].shape[0] == 0
    with pytest.raises(InputError, match=r"trajectories\.h5: no episode 99"):
        read_transitions(pool, episode_ids=[0, 99])


def test_summarise(pool: Path, episodes: list[Episode]) -> None:
    summary = summarise(pool)
    assert summary["episodes"] == len(episodes)
    assert summary["total_steps"] == sum(e.length for e in episodes)
    assert summary["size_bytes"] == pool.stat().st_size
    assert summary["datasets"] == {
        "observations": {"dtype": "float64", "shape": ["T+1", OBS_DIM]},
        "actions": {"dtype": "float32", "shape": ["T", ACT_DIM]},
        "rewards": {"dtype": "float64", "shape": ["T"]},
        "terminations": {"dtype": "bool", "shape": ["T"]},
        "truncations": {"dtype": "bool", "shape": ["T"]},
    }
    assert list(summary["returns"]) == ["expert", "non-expert-1"]
    for tier, stats in summary["returns"].items():
        returns = np.array([e.rewards.sum() for e in episodes if e.tier == tier])
        assert stats["count"] == returns.size
        assert stats["mean"] == pytest.approx(returns.mean())
        assert stats["std"] == pytest.approx(returns.std())
        assert stats["min"] == pytest.approx(returns.min())
        assert stats["max"] == pytest.approx(returns.max())
        lengths = [e.length for e in episodes if e.tier == tier]
        assert summary["lengths"][tier]["min"] == min(lengths)
        assert summary["lengths"][tier]["max"] == max(lengths)


def test_empty_pool(tmp_path: Path) -> None:
    path = tmp_path / "empty.h5"
    write_pool(path, [])
    assert episode_ids(path) == []
    summary = summarise(path)
    assert (summary["episodes"], summary["total_steps"], summary["returns"]) == (0, 0, {})
    assert read_transitions(path)["observations"].shape == (0, 0)


def test_truncated_file(tmp_path: Path, pool: Path) -> None:
    data = pool.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    for read in (episode_ids, summarise, read_transitions, lambda p: read_episode(p, 0),
                 lambda p: list(iter_episodes(p))):
        with pytest.raises(InputError, match=r"cut\.h5: "):
            read(cut)


@pytest.mark.parametrize("content", [b"", b"id,return\n0,1.5\n" * 100, b"\x89HDF\r\n\x1a\n" + bytes(300)])
def test_not_hdf5(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "notes.h5"
    path.write_bytes(content)
    for read in (episode_ids, summarise, read_transitions, lambda p: read_episode(p, 0)):
        with pytest.raises(InputError, match=r"notes\.h5: not a readable HDF5 file"):
            read(path)


def test_hdf5_but_not_a_pool(tmp_path: Path) -> None:
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as file:
        file.create_dataset("weights", data=np.zeros(3))
    with pytest.raises(InputError, match=r"other\.h5: not a pool file"):
        summarise(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"absent\.h5: no such file"):
        read_episode(tmp_path / "absent.h5", 0)


def test_unknown_episode(pool: Path) -> None:
    with pytest.raises(InputError, match=r"trajectories\.h5: no episode 42"):
        read_episode(pool, 42)


def test_writer_refuses_overwrite_and_bad_episodes(tmp_path: Path, pool: Path, episodes: list[Episode]) -> None:
    with pytest.raises(InputError, match="already exists"):
        PoolWriter(pool)
    with pytest.raises(InputError, match="does not exist"):
        PoolWriter(tmp_path / "nowhere" / "pool.h5")
    bad = tmp_path / "bad.h5"
    first = episodes[0]
    cases = [
        [first, first],  # repeated id
        [Episode(**{**vars(first), "observations": first.observations[:-1]})],  # T observations
        [first, Episode(**{**vars(episodes[1]), "actions": np.zeros((episodes[1].length, 2), np.float32)})],
        [Episode(**{**vars(first), "terminations": np.ones(first.length, bool)})],  # done mid-episode
    ]
    for case in cases:
        with pytest.raises(ValueError):
            write_pool(bad, case)
        assert not bad.exists()  # the partial file is dropped, nothing left next to it
        assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_writer_streams_to_disk(tmp_path: Path, episodes: list[Episode]) -> None:
    path = tmp_path / "stream.h5"
    writer = PoolWriter(path)
    for episode in episodes:
        writer.add(episode)
    assert not path.exists()  # in place only once complete
    writer.close()
    writer.close()
    assert episode_ids(path) == list(range(len(episodes)))


def _outside_file(tmp_path: Path) -> Path:
    """A file outside the store holding a 'secret' actions array."""
    outside = tmp_path / "outside.h5"
    with h5py.File(outside, "w") as f:
        f.create_dataset("secret", data=np.full((100, ACT_DIM), 7.0, dtype=np.float32))
    return outside


def _swap_actions(pool: Path, how: str, outside: Path, steps: int) -> None:
    """Replace episode 0's actions with data that lives outside the pool file."""
    with h5py.File(pool, "r+") as f:
        group = f["episode_0"]
        if how != "soft-link-group":
            del group["actions"]
        if how == "external-link":
            group["actions"] = h5py.ExternalLink(str(outside), "secret")
        elif how == "external-storage":
            raw = outside.with_suffix(".bin")
            np.full((steps, ACT_DIM), 7.0, dtype=np.float32).tofile(raw)
            group.create_dataset("actions", shape=(steps, ACT_DIM), dtype=np.float32, external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
        elif how == "virtual":
            layout = h5py.VirtualLayout(shape=(steps, ACT_DIM), dtype=np.float32)
            layout[:] = h5py.VirtualSource(str(outside), "secret", shape=(100, ACT_DIM))[:steps]
            group.create_virtual_dataset("actions", layout)
        elif how == "soft-link-group":
            del f["episode_1"]
            f["episode_1"] = h5py.SoftLink("/episode_2")
        elif how == "extra-external-link":
            group["extra"] = h5py.ExternalLink(str(outside), "secret")
            group.create_dataset("actions", data=np.zeros((steps, ACT_DIM), dtype=np.float32))


@pytest.mark.parametrize("how", ["external-link", "external-storage", "virtual", "soft-link-group", "extra-external-link"])
def test_data_outside_the_file_is_refused_by_every_reader(tmp_path: Path, pool: Path, episodes: list[Episode], how: str):
    from vpil_data.formats.minari_export import _copy_episodes

    outside = _outside_file(tmp_path)
    _swap_actions(pool, how, outside, episodes[0].length)
    with pytest.raises(InputError, match="holds its data itself"):
        _copy_episodes(pool, tmp_path / "export.h5", None, OBS_DIM, ACT_DIM)  # what vpil export minari copies
    if how == "extra-external-link":
        return  # the fast readers read only the datasets they know, none of them outside
    for read in (lambda: read_transitions(pool), lambda: summarise(pool), lambda: list(iter_episodes(pool)),
                 lambda: read_episode(pool, 0 if how != "soft-link-group" else 1)):
        with pytest.raises(InputError, match="holds its data itself"):
            read()
