"""The ``pool`` kind: episodes of every demonstrator tier, and the (s, a) rows they hold."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats import pool_hdf5
from vpil_data.formats.episode import state_action
from vpil_data.formats.tables import read_table, rows
from vpil_data.kinds.base import Kind, TieredMetrics, TierSummary
from vpil_data.kinds.demonstrators import EXPERT, Demonstrators

TRAJECTORIES_FILE = "trajectories.h5"
EPISODES_FILE = "episodes.parquet"
MCAP_FILE = "trajectories.mcap"


@dataclass
class Transitions:
    """Aligned state-action pairs of a set of episodes."""

    observations: np.ndarray  # (n, obs_dim) float64
    actions: np.ndarray  # (n, act_dim) float32, as the env executed them
    episode_ids: np.ndarray  # (n,) int64: the pool episode of each row
    steps: np.ndarray  # (n,) int64: t within the episode
    trajectories: np.ndarray  # (n,) int64: which of the set's trajectories; an episode drawn twice is two

    def features(self) -> np.ndarray:
        """concat(s, a) of every row: what discriminators and classifiers see."""
        return state_action(self.observations, self.actions)


@dataclass(frozen=True)
class PoolMetrics(TieredMetrics):
    """What collect records of a pool: its size, each tier's episodes and returns, its speed."""

    episodes: int
    total_steps: int
    tiers: Mapping[str, TierSummary]
    collect_wall_time_s: float | None = None
    collect_steps_per_s: float | None = None


@dataclass(frozen=True)
class Pool(Kind[PoolMetrics]):
    KIND = "pool"
    SUFFIX = "-pool"
    METRICS = PoolMetrics

    @property
    def env(self) -> EnvSpec:
        """The env the pool was collected in."""
        return EnvSpec.from_config(self.config)

    @property
    def trajectories_file(self) -> Path:
        return self.file(TRAJECTORIES_FILE)

    def episodes(self) -> list[dict]:
        """The episode table: id, tier, demonstrator, return, length, seed, terminated."""
        return rows(read_table(self.file(EPISODES_FILE), "episodes"))

    def tier_of(self) -> dict[int, str]:
        return {row["id"]: row["tier"] for row in self.episodes()}

    def expert_ids(self) -> list[int]:
        """The episodes of the expert tier: ground truth, for the skyline and evaluation only."""
        return [row["id"] for row in self.episodes() if row["tier"] == EXPERT]

    def episode_returns(self, episode_ids: list[int]) -> dict[int, float]:
        """The env returns of these episodes alone: ground truth, for the few labels CAIL is given."""
        wanted = set(int(i) for i in episode_ids)
        found = {row["id"]: float(row["return"]) for row in self.episodes() if row["id"] in wanted}
        if len(found) != len(wanted):
            raise InputError(f"pool {self.ref} has no episode {min(wanted - set(found))}")
        return found

    def transitions(self, episode_ids: list[int]) -> Transitions:
        """The (s, a) rows of these episodes, in this order (an id may repeat)."""
        return Transitions(**pool_hdf5.read_transitions(self.trajectories_file, episode_ids))

    def demonstrators(self) -> Demonstrators:
        """The demonstrators that acted."""
        return self.input(Demonstrators)
