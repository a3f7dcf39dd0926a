"""``vpil evaluate``: re-run the evaluation of a trained ``policy`` artifact, optionally logged to MCAP.

Reads nothing but the policy and its pool's env; writes no artifact (an MCAP log, when
asked, goes to a new file, atomically).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.errors import InputError
from vpil_data.formats import mcap_log
from vpil_data.formats.mcap_scene import McapScene
from vpil_data.kinds import Policy
from vpil_data.kinds.policy import evaluation_seeds
from vpil_data.rl.rollout import run_episodes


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


EPISODES = 10
"""Episodes of a re-run evaluation by default (a training run's own evaluation has its ``eval_episodes``)."""


def run(policy_ref: str, store: Store, episodes: int = EPISODES, seed: int | None = None, deterministic: bool = True,
        mcap: Path | None = None, mcap_scene: McapScene | None = None) -> Evaluation:
    """Evaluate on ``episodes`` seeds (default: the training run's own evaluation seeds).

    ``mcap`` logs the episodes to that new file, with the body poses and frames ``mcap_scene``
    asks for (default none)."""
    mcap_scene = mcap_scene or McapScene()
    if episodes < 1:
        raise InputError(f"--episodes must be positive, got {episodes}")
    if seed is not None and seed < 0:
        raise InputError(f"--seed must be non-negative, got {seed}")
    if mcap is not None and Path(mcap).exists():
        raise InputError(f"{mcap}: already exists; refusing to overwrite it")
    if mcap is not None:
        store.refuse_output_inside(mcap, "the MCAP log")
    mcap_scene.validate(logged=mcap is not None)
    artifact = Policy.resolve(store, policy_ref)
    spec = artifact.env
    mcap_scene.check(spec)  # an env whose episodes cannot be replayed fails before the rollouts
    policy = artifact.load()
    seeds = evaluation_seeds(artifact.seed if seed is None else seed, episodes)
    records = sorted(run_episodes(policy, spec, seeds, deterministic=deterministic, record=mcap is not None),
                     key=lambda r: r.index)
    if mcap is not None:
        logged = (r.as_episode(r.index, "learner", artifact.ref) for r in records)
        mcap_log.write_episodes(Path(mcap), logged, env_id=spec.env_id, dt=spec.describe().dt,
                                metadata={"policy": artifact.ref, "deterministic": str(deterministic)},
                                scene=mcap_scene, env=spec)
    returns = np.array([r.total_return for r in records])
    normalised = artifact.reference().normalise(float(returns.mean()), deterministic)
    return Evaluation(artifact.ref, spec.env_id, returns, np.array([r.length for r in records]), float(normalised),
                      Path(mcap) if mcap is not None else None)
