"""``vpil evaluate``: re-run the evaluation of a trained ``policy`` artifact, optionally logged to MCAP.

Reads nothing but the policy and its pool's env; writes no artifact (an MCAP log, when
asked, goes to a new file, atomically).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpil_data.artifacts.store import Artifact, Store
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats import mcap_log
from vpil_data.formats.episode import Episode
from vpil_data.rl.rollout import run_episodes
from vpil_data.stages import annotate, collect, train


@dataclass(frozen=True)
class Evaluation:
    policy: str
    env_id: str
    returns: np.ndarray
    lengths: np.ndarray
    normalised_mean: float
    mcap: Path | None

    @property
    def mean(self) -> float:
        return float(self.returns.mean())


def policy_env(policy: Artifact, store: Store) -> EnvSpec:
    annotation = store.resolve(policy.manifest["inputs"][0]["ref"], "annotation")
    return collect.pool_env(annotate.source_pool(annotation, store))


def run(policy_ref: str, store: Store, episodes: int = 10, seed: int | None = None, deterministic: bool = True,
        mcap: Path | None = None) -> Evaluation:
    """Evaluate on ``episodes`` seeds (default: the training run's own evaluation seeds)."""
    if episodes < 1:
        raise InputError(f"--episodes must be positive, got {episodes}")
    if mcap is not None and Path(mcap).exists():
        raise InputError(f"{mcap}: already exists; refusing to overwrite it")
    artifact = store.resolve(policy_ref, train.KIND)
    spec = policy_env(artifact, store)
    policy = train.load_policy(artifact)
    seeds = train.evaluation_seeds(artifact.config["seed"] if seed is None else seed, episodes)
    records = sorted(run_episodes(policy, spec, seeds, deterministic=deterministic, record=mcap is not None),
                     key=lambda r: r.index)
    if mcap is not None:
        logged = (Episode(r.index, r.seed, "learner", artifact.ref, r.observations, r.actions, r.rewards,
                          r.terminations, r.truncations) for r in records)
        mcap_log.write_episodes(Path(mcap), logged, env_id=spec.env_id, dt=spec.describe().dt,
                                metadata={"policy": artifact.ref, "deterministic": str(deterministic)})
    returns = np.array([r.total_return for r in records])
    reference = train.Reference.from_record(json.loads(artifact.file("evaluation.json").read_text())["reference"])
    normalised = reference.normalise(float(returns.mean()), deterministic)
    return Evaluation(artifact.ref, spec.env_id, returns, np.array([r.length for r in records]), float(normalised),
                      Path(mcap) if mcap is not None else None)
