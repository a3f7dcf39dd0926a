"""The ``demonstrators`` kind: an expert tier and non-expert tiers of one env, as policies."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from vpil_data.envs.spec import EnvSpec, physics_drift
from vpil_data.errors import InputError
from vpil_data.formats.tables import read_table, rows
from vpil_data.kinds.base import Kind, TieredMetrics, TierSummary
from vpil_data.rl.policy import Actor, load_policy

EXPERT = "expert"
"""The name of the best tier; the non-experts are ``non-expert-1``, ``non-expert-2``, … (worst first)."""
TIERS_FILE = "tiers.parquet"
CHECKPOINTS_FILE = "checkpoints.parquet"
TRAINING_EPISODES_FILE = "training_episodes.parquet"
POLICIES_FOLDER = "policies"
MODE_COLUMNS = ("deterministic_return_mean", "deterministic_return_std", "stochastic_return_mean", "stochastic_return_std")
"""Tier returns in each action mode (mean action, sampled actions); ``return_mean`` is the configured one's."""


def tier_names(n_non_experts: int) -> list[str]:
    """The tiers of a demonstrators artifact with ``n_non_experts`` non-experts, worst first."""
    return [f"non-expert-{k + 1}" for k in range(n_non_experts)] + [EXPERT]


@dataclass(frozen=True)
class DemonstratorsMetrics(TieredMetrics):
    """What training demonstrators records: the env's dimensions, each tier's screened return, the cost."""

    obs_dim: int
    act_dim: int
    tiers: Mapping[str, TierSummary]
    env_steps: int | None = None
    train_wall_time_s: float | None = None
    train_steps_per_s: float | None = None
    seeds_together: list[int] | None = None


@dataclass(frozen=True)
class Demonstrators(Kind[DemonstratorsMetrics]):
    KIND = "demonstrators"
    METRICS = DemonstratorsMetrics

    @property
    def env(self) -> EnvSpec:
        """The env the demonstrators act in."""
        return EnvSpec.from_config(self.config)

    @property
    def measured_with(self) -> dict[str, str]:
        """The package versions the artifact was made under (its manifest's ``environment``)."""
        return dict(self.manifest.get("environment") or {})

    def physics_drift(self) -> dict[str, tuple[str, str]]:
        """Physics packages that run here at another version than it was measured with:
        ``{package: (measured, running)}`` (:func:`vpil_data.envs.spec.physics_drift`)."""
        return physics_drift(self.measured_with)

    def tiers(self) -> list[dict]:
        """The tier table, one dict per tier (non-experts first, the expert last)."""
        return rows(read_table(self.file(TIERS_FILE), "tiers"))

    def policy(self, tier: str) -> Actor:
        """The policy of one tier (a PPO actor-critic or an ARS linear policy)."""
        for row in self.tiers():
            if row["tier"] == tier:
                return load_policy(self.file(row["policy_file"]))
        raise InputError(f"demonstrators {self.ref} has no tier {tier!r}")
