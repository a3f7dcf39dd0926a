"""The ``demonstrators`` kind: an expert tier and non-expert tiers of one env, as policies."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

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


MIN_EXPERT_SEPARATION = 1.0
"""The expert tier's return must exceed the best non-expert tier's by this many pooled standard
deviations, or the tiers are "barely apart": vague feedback rests on an annotator telling an
expert from a non-expert, and α̂ on a classifier doing so."""
MIN_TIER_SEPARATION = 0.5
"""Between non-expert tiers, the same in pooled standard deviations (they need only be ordered)."""


def tier_warnings(tiers: Mapping[str, TierSummary]) -> list[str]:
    """Sentences on tiers (worst first, as :func:`tier_names` orders them) that are not ordered by
    return, or barely apart: the expert from the best non-expert by :data:`MIN_EXPERT_SEPARATION`,
    neighbouring non-experts by :data:`MIN_TIER_SEPARATION` pooled standard deviations."""
    names = [name for name in tier_names(len(tiers) - 1) if name in tiers]
    warnings = []
    for lower, upper in zip(names, names[1:]):
        if tiers[upper].return_mean <= tiers[lower].return_mean:
            warnings.append(f"tiers not ordered by return: {upper} ({tiers[upper].return_mean:,.1f}) is not above "
                            f"{lower} ({tiers[lower].return_mean:,.1f}); train longer (--steps) or choose other tier "
                            "fractions")
    others = [name for name in names if name != EXPERT]
    close = [(a, b, MIN_TIER_SEPARATION) for a, b in zip(others, others[1:])]
    if EXPERT in tiers and others:
        close.append((max(others, key=lambda name: tiers[name].return_mean), EXPERT, MIN_EXPERT_SEPARATION))
    for lower, upper, needed in close:
        low, high = tiers[lower], tiers[upper]
        gap = high.return_mean - low.return_mean
        spread = float(np.sqrt((low.return_std**2 + high.return_std**2) / 2)) or 1e-12
        if 0 < gap / spread < needed or (upper == EXPERT and gap <= 0):
            warnings.append(f"tiers barely apart: {upper} ({high.return_mean:,.1f} ± {high.return_std:,.1f}) is "
                            f"{gap / spread:.2f} standard deviations above {lower} ({low.return_mean:,.1f} ± "
                            f"{low.return_std:,.1f}), less than {needed}: annotators and α̂ will confuse them; train "
                            "longer (--steps)")
    return warnings


@dataclass(frozen=True)
class DemonstratorsMetrics(TieredMetrics):
    """What training demonstrators records: the env's dimensions, each tier's screened return, the
    cost, and :func:`tier_warnings` of its tiers (artifacts made before: none recorded)."""

    obs_dim: int
    act_dim: int
    tiers: Mapping[str, TierSummary]
    env_steps: int | None = None
    train_wall_time_s: float | None = None
    train_steps_per_s: float | None = None
    seeds_together: list[int] | None = None
    tier_warnings: list[str] | None = None


@dataclass(frozen=True)
class Demonstrators(Kind[DemonstratorsMetrics]):
    KIND = "demonstrators"
    METRICS = DemonstratorsMetrics

    @property
    def env(self) -> EnvSpec:
        """The env the demonstrators act in."""
        return EnvSpec.from_config(self.config)

    def tier_warnings(self) -> list[str]:
        """:func:`tier_warnings` of its tiers: not ordered by return, or barely apart."""
        return tier_warnings(self.metrics.tiers)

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
