"""Stage 2: roll out a pool of trajectories from every tier of a demonstrators artifact.

The pool is what the annotator later draws from: ``episodes`` episodes per tier, each
on its own recorded seed, with raw observations and the actions the env executed, so
``(observations[t], actions[t])`` are the aligned pairs of the occupancy measure.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vpil_data.artifacts.store import Draft, Store
from vpil_data.errors import InputError
from vpil_data.formats import mcap_log, pool_hdf5
from vpil_data.formats.mcap_scene import McapScene
from vpil_data.formats.tables import write_table
from vpil_data.rl.rollout import run_episodes
from vpil_data.rl.vec_env import VecEnv
from vpil_data.kinds import Demonstrators, Pool
from vpil_data.kinds.pool import EPISODES_FILE, MCAP_FILE, TRAJECTORIES_FILE
from vpil_data.stages.base import Progress, StageResult, config_dict, find_or_create, no_progress

@dataclass(frozen=True)
class CollectConfig:
    """Settings of ``vpil collect``.

    Attributes:
        demonstrators: ref of the demonstrators artifact.
        episodes: episodes per tier.
        seed: seeds the env resets (one seed per episode, recorded) and the action noise.
        deterministic: act with the mean action instead of sampling; by default the mode the
            demonstrators' tiers were measured in (sampled for PPO ones, as the paper samples;
            the mean action for the shipped ARS ones), so a pool's tiers are the ones listed.
        mcap: also write ``trajectories.mcap`` for Foxglove.
        n_envs: envs stepped in parallel per tier.
        name: the artifact's name (default: the demonstrators' name ending in ``-pool``).
        mcap_scene: the robot in ``trajectories.mcap``: body poses and rendered frames
            (:class:`~vpil_data.formats.mcap_scene.McapScene`; they need ``mcap``). Its settings
            enter the manifest and the fingerprint only where they differ from the defaults, so a
            pool collected before they existed is found again.
    """

    demonstrators: str
    episodes: int = 100
    seed: int = 0
    deterministic: bool | None = None
    mcap: bool = False
    n_envs: int = 8
    name: str | None = None
    mcap_scene: McapScene = field(default_factory=McapScene)

    def validate(self) -> None:
        if self.episodes < 1:
            raise InputError(f"--episodes must be positive, got {self.episodes}")
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        if self.n_envs < 1:
            raise InputError(f"n_envs must be positive, got {self.n_envs}")
        self.mcap_scene.validate(logged=self.mcap)


def episode_seed(seed: int, episode_id: int) -> int:
    """The env reset seed of one pool episode: a function of the pool seed and the id only."""
    return int(np.random.SeedSequence([seed, 0, episode_id]).generate_state(1)[0])


def action_seed(seed: int, tier_index: int) -> int:
    """The action-noise seed of one tier's rollouts."""
    return int(np.random.SeedSequence([seed, 1, tier_index]).generate_state(1)[0])


def run(config: CollectConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Collect the pool; write a ``pool`` artifact (trajectories.h5, episodes.parquet)."""
    config.validate()
    source = Demonstrators.resolve(store, config.demonstrators)
    env = source.env
    config.mcap_scene.check(env)  # an env whose episodes cannot be replayed fails before the rollouts
    tiers = source.tiers()
    name = config.name or source.child_name(Pool.SUFFIX)
    deterministic = bool(source.config.get("deterministic", False)) if config.deterministic is None else config.deterministic
    plain = config_dict(config, left_out_when_default=("mcap_scene",)) | {"demonstrators": source.ref, "name": name, "env_id": env.env_id,
                                   "env_kwargs": dict(env.kwargs), "deterministic": deterministic}
    total = config.episodes * len(tiers)

    def write(draft: Draft) -> None:
        table = {column: [] for column in ("id", "tier", "demonstrator", "return", "length", "seed", "terminated")}
        steps_done = 0
        start = time.perf_counter()
        with pool_hdf5.PoolWriter(draft.path / TRAJECTORIES_FILE) as writer, VecEnv(env, config.n_envs) as envs:
            for k, tier in enumerate(tiers):
                policy = source.policy(tier["tier"])
                ids = range(k * config.episodes, (k + 1) * config.episodes)
                seeds = [episode_seed(config.seed, i) for i in ids]
                records = sorted(
                    run_episodes(policy, env, seeds, deterministic=deterministic,
                                 action_seed=action_seed(config.seed, k), record=True, envs=envs),
                    key=lambda r: r.index,
                )
                for record in records:
                    episode = record.as_episode(ids[record.index], tier["tier"], f"step-{tier['checkpoint_step']}")
                    writer.add(episode)
                    for column, value in zip(table, (episode.episode_id, episode.tier, episode.demonstrator,
                                                     episode.total_return, episode.length, episode.seed,
                                                     bool(episode.terminations[-1]))):
                        table[column].append(value)
                    steps_done += episode.length
                    progress("collect", len(table["id"]), total, tier=tier["tier"], steps=steps_done)
        wall = time.perf_counter() - start
        write_table(draft.path / EPISODES_FILE, "episodes", table)
        if config.mcap:
            mcap_log.write_episodes(draft.path / MCAP_FILE, pool_hdf5.iter_episodes(draft.path / TRAJECTORIES_FILE),
                                    env_id=env.env_id, dt=env.describe().dt, metadata={"pool": name},
                                    scene=config.mcap_scene, env=env,
                                    progress=lambda done: progress("mcap", done, total))
        returns = np.asarray(table["return"])
        tier_column = np.asarray(table["tier"])
        draft.metrics.update({
            "episodes": len(table["id"]),
            "total_steps": steps_done,
            "collect_wall_time_s": round(wall, 2),
            "collect_steps_per_s": round(steps_done / wall, 1),
            "tiers": {t["tier"]: {"episodes": int((tier_column == t["tier"]).sum()),
                                  "return_mean": float(returns[tier_column == t["tier"]].mean()),
                                  "return_std": float(returns[tier_column == t["tier"]].std())} for t in tiers},
        })

    return find_or_create(store, Pool, name, plain, [source], write, force)
