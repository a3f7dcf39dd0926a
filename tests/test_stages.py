"""Stages 1 and 2 for real, on small budgets: demonstrators, collect, export."""

import gymnasium as gym
import numpy as np
import pytest

from conftest import tiny_demonstrators_config
from vpil_data.errors import InputError
from vpil_data.formats import mcap_log, pool_hdf5
from vpil_data.formats.tables import read_table, rows
from vpil_data.stages import collect, demonstrators, export
from vpil_data.kinds import Demonstrators


def test_select_tiers_picks_best_then_nearest_fractions():
    steps = [0, 10, 20, 30, 40, 50]
    means = [10.0, 290.0, 340.0, 480.0, 1000.0, 990.0]
    chosen = demonstrators.select_tiers(steps, means, (0.3, 0.5))
    assert chosen["expert"] == (4, 1.0)
    assert chosen["non-expert-1"] == (1, 0.3)  # 290 is nearest to 300
    assert chosen["non-expert-2"] == (3, 0.5)  # 480 is nearest to 500


def test_select_tiers_takes_non_experts_from_before_the_expert():
    # 480 at step 50 is nearest to 50 % of 1000 but comes after the expert: 340 at step 20 is taken.
    chosen = demonstrators.select_tiers([0, 10, 20, 30, 40, 50], [10.0, 290.0, 340.0, 1000.0, 600.0, 480.0], (0.3, 0.5))
    assert chosen["expert"] == (3, 1.0)
    assert chosen["non-expert-1"] == (1, 0.3) and chosen["non-expert-2"] == (2, 0.5)


def test_select_tiers_never_reuses_a_checkpoint():
    chosen = demonstrators.select_tiers([0, 1, 2], [5.0, 5.0, 100.0], (0.3, 0.5))
    assert len({index for index, _ in chosen.values()}) == 3


def test_select_tiers_ranks_the_expert_by_its_score_and_the_others_by_their_means():
    # A falling gait (mean 1000, spread 600) scores below a steady one (mean 900, spread 10).
    steps, means = [0, 10, 20, 30], [10.0, 300.0, 900.0, 1000.0]
    chosen = demonstrators.select_tiers(steps, means, (0.3,), expert_scores=[10.0, 290.0, 890.0, 400.0])
    assert chosen["expert"] == (2, 1.0)
    assert chosen["non-expert-1"] == (1, 0.3)  # 300 is 30 % of the expert's mean, 900


@pytest.mark.parametrize("score, expert_index", [("mean", 2), ("steady", 1)])
def test_the_steady_expert_score_picks_the_checkpoint_that_does_not_fall(store, monkeypatch, score, expert_index):
    # The three checkpoints' screening returns: the last has the best mean but falls in one episode of two.
    screened = iter([[1.0, 1.0], [6.0, 6.0], [20.0, 0.0]])

    def fake_evaluate(policy, env, seeds, **kwargs):
        returns = next(screened, None)
        returns = np.full(len(seeds), 3.0) if returns is None else np.asarray(returns)
        return returns, np.full(len(returns), 10.0)

    monkeypatch.setattr(demonstrators, "evaluate", fake_evaluate)
    artifact = demonstrators.run(tiny_demonstrators_config(expert_score=score, name=f"score-{score}"), store).artifact
    steps = [row["step"] for row in rows(read_table(artifact.file("checkpoints.parquet"), "checkpoints"))]
    expert = next(t for t in artifact.tiers() if t["tier"] == "expert")
    assert expert["checkpoint_step"] == steps[expert_index]
    # the default stays out of the config, so artifacts made before the option keep their fingerprint
    assert ("expert_score" in artifact.config) == (score != "mean")


def test_demonstrators_artifact(pipeline):
    store, trained, _ = pipeline
    tiers = Demonstrators.of(trained).tiers()
    assert [t["tier"] for t in tiers] == ["non-expert-1", "non-expert-2", "expert"]
    assert all(t["episodes"] == 3 for t in tiers)
    screened = rows(read_table(trained.file("checkpoints.parquet"), "checkpoints"))
    assert screened[0]["step"] == 0 and len(screened) >= 3
    expert_step = next(t["checkpoint_step"] for t in tiers if t["tier"] == "expert")
    best = max(screened, key=lambda r: (r["return_mean"], r["step"]))
    assert best["step"] == expert_step
    for tier in tiers:
        policy = Demonstrators.of(trained).policy(tier["tier"])
        assert policy.obs_dim == 4 and policy.act_dim == 1
    assert store.verify(trained) == []
    assert trained.config["ppo"]["n_envs"] == 4  # the full config is in the manifest
    # every tier measured in both action modes on the same seeds; return_mean is the configured (sampled) one
    for tier in tiers:
        assert tier["return_mean"] == tier["stochastic_return_mean"]
        assert tier["return_std"] == tier["stochastic_return_std"]
    assert any(t["deterministic_return_mean"] != t["stochastic_return_mean"] for t in tiers)


def test_a_table_written_before_an_optional_column_still_reads(tmp_path):
    from vpil_data.formats.tables import arrow_schema

    import pyarrow as pa
    import pyarrow.parquet as pq

    old = arrow_schema("tiers")
    old = pa.schema([f for f in old if not f.name.startswith(("deterministic_", "stochastic_"))])
    path = tmp_path / "tiers.parquet"
    pq.write_table(pa.table({f.name: pa.array([1.0 if f.type == pa.float64() else 1 if f.type == pa.int64() else "x"],
                                               type=f.type) for f in old}), path)
    assert "stochastic_return_mean" not in rows(read_table(path, "tiers"))[0]
    broken = pa.schema([f for f in old if f.name != "return_mean"])  # a required column missing is damage
    pq.write_table(pa.table({f.name: pa.array([1.0 if f.type == pa.float64() else 1 if f.type == pa.int64() else "x"],
                                               type=f.type) for f in broken}), path)
    with pytest.raises(InputError, match="does not match schema"):
        read_table(path, "tiers")


def test_pool_contents_match_table_and_seeds(pipeline):
    _, trained, pool = pipeline
    table = rows(read_table(pool.file("episodes.parquet"), "episodes"))
    h5 = pool.file("trajectories.h5")
    assert [r["id"] for r in table] == pool_hdf5.episode_ids(h5) == list(range(9))
    assert {r["tier"] for r in table} == {"expert", "non-expert-1", "non-expert-2"}
    env = gym.make("InvertedPendulum-v5")
    for row in table:
        episode = pool_hdf5.read_episode(h5, row["id"])
        assert row["return"] == pytest.approx(episode.total_return)
        assert row["length"] == episode.length and row["seed"] == episode.seed == collect.episode_seed(4, row["id"])
        first, _ = env.reset(seed=row["seed"])
        assert np.array_equal(first, episode.observations[0])  # the recorded seed replays the episode start
        assert episode.tier == row["tier"]


def test_pool_replays_exactly_from_seed_and_actions(pipeline):
    """(s_t, a_t) are aligned: stepping the env with the stored actions reproduces the stored states."""
    _, _, pool = pipeline
    episode = pool_hdf5.read_episode(pool.file("trajectories.h5"), 7)
    env = gym.make("InvertedPendulum-v5")
    obs, _ = env.reset(seed=episode.seed)
    for t in range(episode.length):
        assert np.array_equal(obs, episode.observations[t])
        obs, reward, terminated, truncated, _ = env.step(episode.actions[t])
        assert reward == episode.rewards[t] and terminated == episode.terminations[t]
    assert np.array_equal(obs, episode.observations[-1])


def test_same_seed_gives_byte_identical_pool(pipeline):
    store, trained, pool = pipeline
    again = collect.run(collect.CollectConfig(trained.ref, episodes=3, seed=4, mcap=True, n_envs=3), store, force=True)
    assert again.artifact.version > pool.version  # a version of its own (other tests of the shared store add theirs)
    for name in ("trajectories.h5", "episodes.parquet", "trajectories.mcap"):
        assert again.artifact.manifest["files"][name]["sha256"] == pool.manifest["files"][name]["sha256"], name
    other = collect.run(collect.CollectConfig(trained.ref, episodes=3, seed=5, n_envs=3), store).artifact
    assert other.manifest["files"]["trajectories.h5"]["sha256"] != pool.manifest["files"]["trajectories.h5"]["sha256"]


def test_same_seed_gives_identical_demonstrators(tmp_path, pipeline):
    from vpil_data.artifacts import Store

    _, trained, _ = pipeline
    rebuilt = demonstrators.run(tiny_demonstrators_config(), Store(tmp_path / "other")).artifact
    for name in ("policies/expert.pt", "tiers.parquet", "checkpoints.parquet", "training_episodes.parquet"):
        assert rebuilt.manifest["files"][name]["sha256"] == trained.manifest["files"][name]["sha256"], name


def test_rerun_finds_existing_artifact(pipeline):
    store, trained, pool = pipeline
    result = collect.run(collect.CollectConfig(trained.ref, episodes=3, seed=4, mcap=True, n_envs=3), store)
    assert result.reused
    assert result.artifact.manifest["fingerprint"] == pool.manifest["fingerprint"]


def test_mcap_log_matches_pool(pipeline):
    _, _, pool = pipeline
    summary = mcap_log.summarise(pool.file("trajectories.mcap"))
    steps = pool.metrics.total_steps
    counts = {c["topic"]: c["messages"] for c in summary["channels"]}
    assert counts == {"/observation": steps + 9, "/action": steps, "/reward": steps, "/episode": 9}
    for episode_id in (0, 8):
        from_log = mcap_log.read_episode(pool.file("trajectories.mcap"), episode_id)
        from_h5 = pool_hdf5.read_episode(pool.file("trajectories.h5"), episode_id)
        assert np.array_equal(from_log.observations, from_h5.observations)
        assert np.array_equal(from_log.actions, from_h5.actions)


def test_export_minari_and_mcap(pipeline, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari")
    _, _, pool = pipeline
    folder = export.export(pool, "minari", tmp_path / "datasets")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    dataset = minari.load_dataset(str(folder.relative_to(tmp_path / "datasets")))
    assert dataset.total_episodes == 9 and dataset.total_steps == pool.metrics.total_steps
    for exported in dataset.iterate_episodes():
        source = pool_hdf5.read_episode(pool.file("trajectories.h5"), exported.id)
        assert np.array_equal(exported.observations, source.observations)
        assert np.array_equal(exported.actions, source.actions)
    log = export.export(pool, "mcap", tmp_path / "logs")
    assert mcap_log.summarise(log)["messages"] == mcap_log.summarise(pool.file("trajectories.mcap"))["messages"]
    with pytest.raises(InputError):
        export.export(pool, "mcap", tmp_path / "logs")  # never overwrites


@pytest.mark.parametrize("overrides, message", [
    ({"env_id": "NoSuchEnv-v0"}, "unknown env id"),
    ({"env_id": "CartPole-v1"}, "Discrete action space"),
    ({"steps": -1}, "--steps must be positive"),
    ({"tier_fractions": (0.5, 0.3)}, "tier fractions"),
    ({"seed": -2}, "non-negative"),
])
def test_demonstrators_bad_input(tmp_path, overrides, message):
    from vpil_data.artifacts import Store

    store = Store(tmp_path / "store")
    with pytest.raises(InputError, match=message):
        demonstrators.run(tiny_demonstrators_config(**overrides), store)
    assert store.list() == []


def test_collect_bad_input(pipeline):
    store, trained, _ = pipeline
    with pytest.raises(InputError, match="--episodes must be positive"):
        collect.run(collect.CollectConfig(trained.ref, episodes=0), store)
    with pytest.raises(InputError, match="unknown demonstrators"):
        collect.run(collect.CollectConfig("missing@1"), store)


def test_tier_warnings_say_when_tiers_are_unordered_or_barely_apart(pipeline):
    from vpil_data.kinds.base import TierSummary
    from vpil_data.kinds.demonstrators import tier_warnings
    from vpil_data.report.tables import table1

    shipped_hopper = {"non-expert-1": TierSummary(1104.3, 37.0), "non-expert-2": TierSummary(1475.3, 387.1),
                      "expert": TierSummary(3527.7, 4.3)}
    assert tier_warnings(shipped_hopper) == []
    # the short demonstrators: non-expert-2 below non-expert-1, the expert barely above
    short = {"non-expert-1": TierSummary(500.0, 50.0), "non-expert-2": TierSummary(300.0, 40.0),
             "expert": TierSummary(520.0, 100.0)}
    unordered, close = tier_warnings(short)
    assert unordered.startswith("tiers not ordered by return: non-expert-2 (300.0) is not above non-expert-1")
    assert close.startswith("tiers barely apart: expert (520.0 ± 100.0) is 0.25 standard deviations above "
                            "non-expert-1")  # against the best non-expert, not its neighbour
    _, trained, _ = pipeline
    assert trained.metrics.tier_warnings == trained.tier_warnings()  # recorded as the stage measured them
    table = table1([trained])
    assert ("tiers" in table.columns) == bool(trained.tier_warnings())
