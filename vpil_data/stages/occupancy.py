"""Stage: empirical occupancy measures of Γ+ and Γ−, and Theorem 2's recovery made visible.

Per-transition weights of the discounted empirical occupancy (paper, section 3.1):
transition t of a trajectory gets (1 − γ)γ^t, normalised so every trajectory sums to one
(truncated trajectories are not under-weighted), and each side's trajectories share its
mass equally (an episode drawn twice counts twice). γ = 1 weighs every step of a
trajectory the same, still with every trajectory weighing the same: the unit Theorem 2
counts (the reference code pools transitions instead, so long episodes weigh more; see
:mod:`vpil_data.imitation.sampling`).

Theorem 2 gives p_E = (1 + α)/(2α) p+ − (1 − α)/(2α) p−. On a 2-D PCA projection of
(s, a) the stage histograms p+, p−, the recovered p_E and, for diagnostics only, the true
expert part (read from the annotation's ground truth), saves them as ``recovery.png`` and
reports the total-variation distance between recovered and true.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

import vpil_schemas
from vpil_data.artifacts.store import Draft, Store
from vpil_data.errors import InputError
from vpil_data.feedback import recover_expert, total_variation
from vpil_data.formats.tables import write_table
from vpil_data.kinds import Annotation, Occupancy
from vpil_data.kinds.occupancy import NORMALISATION_FILE, RECOVERY_PLOT, WEIGHTS_FILE
from vpil_data.report import plots
from vpil_data.stages.base import Progress, StageResult, config_dict, find_or_create, no_progress

@dataclass(frozen=True)
class OccupancyConfig:
    """Settings of ``vpil occupancy``.

    Attributes:
        annotation: ref of the annotation artifact.
        gamma: discount of the occupancy measure; 1 = every step of a trajectory the same.
        alpha: α for the recovery plot (default: the annotation's configured α).
        bins: histogram bins per axis of the 2-D projection.
        name: the artifact's name (default: the annotation's name ending in ``-occupancy``).
    """

    annotation: str
    gamma: float = 0.99
    alpha: float | None = None
    bins: int = 40
    name: str | None = None

    def validate(self) -> None:
        if not 0 < self.gamma <= 1:
            raise InputError(f"--gamma must be in (0, 1], got {self.gamma}")
        if self.alpha is not None and not 0 < self.alpha <= 1:
            raise InputError(f"--alpha must be in (0, 1], got {self.alpha}")
        if self.bins < 2:
            raise InputError(f"bins must be at least 2, got {self.bins}")


def transition_weights(trajectories: np.ndarray, steps: np.ndarray, gamma: float) -> np.ndarray:
    """Occupancy weight of every transition; they sum to one over the set.

    Step t of a trajectory weighs (1 − γ)γ^t, normalised within its trajectory (γ = 1: every
    step the same), and every trajectory weighs the same: the trajectory-counting mixture of
    Theorem 2. ``trajectories`` is each row's trajectory (an episode drawn twice is two).
    """
    raw = np.ones(len(steps)) if gamma == 1.0 else (1 - gamma) * gamma ** steps.astype(np.float64)
    _, inverse = np.unique(trajectories, return_inverse=True)
    per_trajectory = np.bincount(inverse, weights=raw)
    return raw / per_trajectory[inverse] / len(per_trajectory)


def run(config: OccupancyConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Compute occupancy weights and statistics; write an ``occupancy`` artifact with the recovery plot."""
    config.validate()
    annotation = Annotation.resolve(store, config.annotation)
    alpha = config.alpha if config.alpha is not None else annotation.alpha
    if alpha is None:
        raise InputError(f"annotation {annotation.ref} has no configured α (human labels): pass --alpha")
    name = config.name or annotation.child_name(Occupancy.SUFFIX)
    plain = config_dict(config) | {"annotation": annotation.ref, "alpha": alpha, "name": name}

    def write(draft: Draft) -> None:
        gamma = annotation.gamma()
        sides = {"plus": gamma.plus, "minus": gamma.minus}
        weights = {side: transition_weights(t.trajectories, t.steps, config.gamma) for side, t in sides.items()}
        write_table(draft.path / WEIGHTS_FILE, "occupancy-weights", {
            "side": [side for side, t in sides.items() for _ in range(len(t.steps))],
            "episode_id": np.concatenate([t.episode_ids for t in sides.values()]).tolist(),
            "step": np.concatenate([t.steps for t in sides.values()]).tolist(),
            "weight": np.concatenate(list(weights.values())).tolist(),
        })
        observations = np.concatenate([gamma.plus.observations, gamma.minus.observations])
        actions = np.concatenate([gamma.plus.actions, gamma.minus.actions]).astype(np.float64)
        statistics = {"observation_mean": observations.mean(0).tolist(), "observation_std": observations.std(0).tolist(),
                      "action_mean": actions.mean(0).tolist(), "action_std": actions.std(0).tolist(),
                      "transitions": int(len(observations))}
        vpil_schemas.validate("occupancy-normalisation", statistics)
        (draft.path / NORMALISATION_FILE).write_text(json.dumps(statistics, indent=1) + "\n")
        progress("occupancy", 1, 2)

        # Diagnostics: project (s, a) to 2-D and compare the recovered expert with the true one.
        features = np.concatenate([gamma.plus.features(), gamma.minus.features()])
        centred = (features - features.mean(0)) / (features.std(0) + 1e-8)
        _, _, components = np.linalg.svd(centred[:: max(1, len(centred) // 20_000)], full_matrices=False)
        projected = centred @ components[:2].T
        edges = [np.linspace(np.percentile(projected[:, k], 0.5), np.percentile(projected[:, k], 99.5), config.bins + 1)
                 for k in range(2)]
        n_plus = len(gamma.plus.steps)
        histogram = lambda rows, w: np.histogram2d(projected[rows, 0], projected[rows, 1], edges, weights=w)[0]  # noqa: E731
        p_plus = histogram(slice(0, n_plus), weights["plus"])
        p_minus = histogram(slice(n_plus, None), weights["minus"])
        recovered = recover_expert(p_plus, p_minus, alpha)

        truth = annotation.truth()  # diagnostics only: never fed to a learner
        experts = {e["episode_id"] for e in truth["episodes"] if e["expert"]}
        ids = np.concatenate([gamma.plus.episode_ids, gamma.minus.episode_ids])
        steps = np.concatenate([gamma.plus.steps, gamma.minus.steps])
        # Γ−'s trajectory numbers after Γ+'s, so that no two trajectories of Γ+ ∪ Γ− share one
        units = np.concatenate([gamma.plus.trajectories, gamma.minus.trajectories + gamma.plus.trajectories.max() + 1])
        is_expert = np.isin(ids, list(experts))
        p_true = histogram(is_expert, transition_weights(units[is_expert], steps[is_expert], config.gamma))
        p_non_expert = histogram(~is_expert, transition_weights(units[~is_expert], steps[~is_expert], config.gamma))
        # The histograms miss the mass outside the plotted range; compare shapes on it.
        normalise = lambda h: h / h.sum() if h.sum() > 0 else h  # noqa: E731
        recovered_shape = normalise(np.clip(recovered, 0, None))
        tv_recovered = total_variation(recovered_shape, normalise(p_true))
        tv_gamma_plus = total_variation(normalise(p_plus), normalise(p_true))
        metrics = {
            "alpha": alpha, "gamma": config.gamma,
            "tv_recovered_vs_true_expert": tv_recovered, "tv_gamma_plus_vs_true_expert": tv_gamma_plus,
            "tv_gamma_minus_vs_true_expert": total_variation(normalise(p_minus), normalise(p_true)),
            "recovered_negative_mass": float(-recovered[recovered < 0].sum()),
            "gamma_plus_transitions": int(n_plus), "gamma_minus_transitions": int(len(steps) - n_plus),
            "pca_explained_variance": float((components[:2] @ centred.T).var(axis=1).sum() / centred.var(axis=0).sum()),
        }
        draft.metrics.update(metrics)
        plots.occupancy_recovery(draft.path / RECOVERY_PLOT, edges, [p_plus, p_minus, recovered, p_true, p_non_expert],
                                 alpha, tv_recovered, tv_gamma_plus)
        progress("occupancy", 2, 2)

    return find_or_create(store, Occupancy, name, plain, [annotation], write, force)

