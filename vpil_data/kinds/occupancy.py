"""The ``occupancy`` kind: per-trajectory occupancy weights of Γ±, input statistics, Theorem 2's plot."""

from __future__ import annotations

from dataclasses import dataclass

from vpil_data.kinds.annotation import Annotation
from vpil_data.kinds.base import Kind, Metrics

WEIGHTS_FILE = "weights.parquet"
NORMALISATION_FILE = "normalisation.json"
RECOVERY_PLOT = "recovery.png"


@dataclass(frozen=True)
class OccupancyMetrics(Metrics):
    """Theorem 2's diagnostics on a 2-D projection of (s, a): total-variation distances to the
    true expert occupancy of the recovered p_E and of Γ+ alone (ground truth, for evaluation)."""

    alpha: float
    tv_recovered_vs_true_expert: float
    tv_gamma_plus_vs_true_expert: float
    tv_gamma_minus_vs_true_expert: float | None = None
    recovered_negative_mass: float | None = None


@dataclass(frozen=True)
class Occupancy(Kind[OccupancyMetrics]):
    KIND = "occupancy"
    SUFFIX = "-occupancy"
    METRICS = OccupancyMetrics

    def annotation(self) -> Annotation:
        return self.input(Annotation)
