"""Export of a pool as a Minari dataset, read back with minari itself."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from vpil_data.errors import InputError
from vpil_data.formats.episode import Episode
from vpil_data.formats.minari_export import (
    MINARI_VERSION,
    check_dataset_id,
    export_minari,
    minari_dataset_id,
    serialise_box,
)
from vpil_data.formats.pool_hdf5 import read_episode, write_pool

minari = pytest.importorskip("minari")

FIELDS = ("observations", "actions", "rewards", "terminations", "truncations")


@pytest.fixture(scope="module")
def spaces() -> tuple[gym.spaces.Box, gym.spaces.Box]:
    env = gym.make("Hopper-v5")
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


@pytest.fixture
def episodes(spaces) -> list[Episode]:
    obs_space, act_space = spaces
    rng = np.random.default_rng(7)
    result = []
    for eid in range(6):
        steps = int(rng.integers(3, 40))
        terminations = np.zeros(steps, dtype=bool)
        terminations[-1] = eid % 3 != 0
        truncations = ~terminations & (np.arange(steps) == steps - 1)
        result.append(Episode(
            episode_id=eid, seed=int(rng.integers(2**32)), tier="expert" if eid < 3 else "non-expert-1",
            demonstrator=f"step-{eid}",
            observations=rng.normal(size=(steps + 1, obs_space.shape[0])),
            actions=rng.uniform(act_space.low, act_space.high, size=(steps, act_space.shape[0])).astype(np.float32),
            rewards=rng.normal(size=steps), terminations=terminations, truncations=truncations,
        ))
    return result


@pytest.fixture
def pool(tmp_path: Path, episodes: list[Episode]) -> Path:
    path = tmp_path / "trajectories.h5"
    write_pool(path, episodes)
    return path


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def export(pool: Path, root: Path, dataset_id: str, spaces, **kwargs) -> Path:
    obs_space, act_space = spaces
    return export_minari(pool, root, dataset_id, observation_space=obs_space, action_space=act_space, **kwargs)


def test_minari_loads_the_export(pool: Path, root: Path, spaces, episodes: list[Episode]) -> None:
    dataset_id = minari_dataset_id("hopper-test", 1)
    assert dataset_id == "vpil/hopper-test/all-v1"
    folder = export(pool, root, dataset_id, spaces, env_id="Hopper-v5", author="vpil tests",
                    description="synthetic episodes", algorithm_name="ppo", ref_min_score=-10.0, ref_max_score=10.0)
    assert folder == root / dataset_id
    assert sorted(p.name for p in (folder / "data").iterdir()) == ["main_data.hdf5", "metadata.json"]

    dataset = minari.load_dataset(dataset_id)
    assert dataset.id == dataset_id
    assert dataset.total_episodes == len(episodes)
    assert dataset.total_steps == sum(e.length for e in episodes)
    assert dataset.observation_space == spaces[0] and dataset.action_space == spaces[1]
    assert dataset.env_spec.id == "Hopper-v5"
    assert dataset.minari_version == MINARI_VERSION
    got = list(dataset.iterate_episodes())
    assert [e.id for e in got] == list(range(len(episodes)))
    for episode, want in zip(got, episodes):
        for name in FIELDS:
            value = getattr(episode, name)
            assert value.dtype == getattr(want, name).dtype
            np.testing.assert_array_equal(value, getattr(want, name))
    metadata = list(dataset.storage.get_episode_metadata(range(len(episodes))))
    assert [m["seed"] for m in metadata] == [e.seed for e in episodes]
    assert [m["total_steps"] for m in metadata] == [e.length for e in episodes]
    assert [m["tier"] for m in metadata] == [e.tier.encode() for e in episodes]

    assert dataset_id in minari.list_local_datasets()
    assert minari.get_normalized_score(dataset, np.array([0.0])) == pytest.approx([0.5])
    env = dataset.recover_environment()
    assert env.spec.id == "Hopper-v5"
    env.close()
    info = dataset.storage.metadata
    assert info["author"] == {"vpil tests"} and info["description"] == "synthetic episodes"
    # our reader reads the export too
    np.testing.assert_array_equal(read_episode(folder / "data" / "main_data.hdf5", 2).actions, episodes[2].actions)


def test_metadata_is_what_minari_writes(pool: Path, root: Path, spaces) -> None:
    folder = export(pool, root, "vpil/p/all-v0", spaces, env_id="Hopper-v5")
    raw = json.loads((folder / "data" / "metadata.json").read_text())
    from minari.serialization import serialize_space

    assert raw["observation_space"] == serialize_space(spaces[0])
    assert raw["action_space"] == serialize_space(spaces[1])
    assert raw["env_spec"] == gym.spec("Hopper-v5").to_json()
    assert {"dataset_id", "total_episodes", "total_steps", "data_format", "jpeg_encoding",
            "minari_version", "dataset_size"} <= set(raw)
    assert raw["data_format"] == "hdf5" and raw["jpeg_encoding"] is False
    assert MINARI_VERSION in minari.supported_dataset_versions
    # every namespace level is marked, as minari.create_dataset_from_buffers does
    assert json.loads((root / "vpil" / "namespace_metadata.json").read_text()) == {}
    assert (root / "vpil" / "p" / "namespace_metadata.json").exists()


def test_one_tier_is_renumbered(pool: Path, root: Path, spaces, episodes: list[Episode]) -> None:
    dataset_id = minari_dataset_id("hopper-test", 2, "non-expert-1")
    export(pool, root, dataset_id, spaces, tier="non-expert-1")
    dataset = minari.load_dataset(dataset_id)
    want = [e for e in episodes if e.tier == "non-expert-1"]
    assert dataset.total_episodes == len(want) and dataset.env_spec is None
    for episode, source in zip(dataset.iterate_episodes(), want):
        np.testing.assert_array_equal(episode.observations, source.observations)
        np.testing.assert_array_equal(episode.rewards, source.rewards)
    metadata = list(dataset.storage.get_episode_metadata(range(len(want))))
    assert [int(m["id"]) for m in metadata] == list(range(len(want)))
    assert [int(m["pool_episode_id"]) for m in metadata] == [e.episode_id for e in want]
    with pytest.raises(InputError, match=r"trajectories\.h5: no episodes of tier 'novice'"):
        export(pool, root, "vpil/hopper-test/novice-v2", spaces, tier="novice")


def test_overwrite_refused(pool: Path, root: Path, spaces) -> None:
    folder = export(pool, root, "vpil/p/all-v0", spaces)
    before = (folder / "data" / "main_data.hdf5").read_bytes()
    with pytest.raises(InputError, match="already exists; refusing to overwrite"):
        export(pool, root, "vpil/p/all-v0", spaces)
    assert (folder / "data" / "main_data.hdf5").read_bytes() == before


def test_failed_export_leaves_nothing(pool: Path, root: Path, tmp_path: Path) -> None:
    wrong = gym.spaces.Box(-1.0, 1.0, shape=(5,), dtype=np.float64)
    action = gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    with pytest.raises(InputError, match=r"obs/act dims \(11, 3\)"):
        export_minari(pool, root, "vpil/p/all-v0", observation_space=wrong, action_space=action)
    assert not (root / "vpil" / "p" / "all-v0").exists()
    assert [p.name for p in (root / "vpil" / "p").iterdir()] == []  # no temporary folder left
    with pytest.raises(InputError, match=r"no such file"):
        export_minari(tmp_path / "absent.h5", root, "vpil/p/all-v0", observation_space=wrong, action_space=action)
    with pytest.raises(InputError, match="flat gymnasium Box"):
        export_minari(pool, root, "vpil/p/all-v0", observation_space=gym.spaces.Discrete(3), action_space=action)


def test_dataset_ids() -> None:
    from minari.dataset.minari_dataset import parse_dataset_id

    assert minari_dataset_id("hopper.v5-pool", 3, "expert") == "vpil/hopper_v5-pool/expert-v3"
    assert parse_dataset_id(minari_dataset_id("hopper.v5-pool", 3, "non-expert-2")) == (
        "vpil/hopper_v5-pool", "non-expert-2", 3)
    for good in ("name-v0", "ab/name-v12", "vpil/pool/all-v1"):
        check_dataset_id(good)
        parse_dataset_id(good)
    for bad in ("name", "vpil/pool/all", "a/name-v0", "vpil/po.ol/all-v0", "vpil//all-v0", "/x-v0", "-v0"):
        with pytest.raises(InputError, match="bad Minari dataset id"):
            check_dataset_id(bad)


def test_serialise_box_matches_minari(spaces) -> None:
    from minari.serialization import deserialize_space, serialize_space

    for space in (*spaces, gym.spaces.Box(np.array([0.0, -np.inf]), np.array([1.0, 2.0]), dtype=np.float64)):
        assert serialise_box(space) == serialize_space(space)
        assert deserialize_space(serialise_box(space)) == space
