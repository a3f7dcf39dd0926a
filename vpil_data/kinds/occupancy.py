"""The ``occupancy`` kind: per-trajectory occupancy weights of Γ±, input statistics, Theorem 2's plot."""

from __future__ import annotations

from dataclasses import dataclass

from vpil_data.kinds.annotation import Annotation
from vpil_data.kinds.base import Kind

WEIGHTS_FILE = "weights.parquet"
NORMALISATION_FILE = "normalisation.json"
RECOVERY_PLOT = "recovery.png"


@dataclass(frozen=True)
class Occupancy(Kind):
    KIND = "occupancy"
    SUFFIX = "-occupancy"

    def annotation(self) -> Annotation:
        return self.input(Annotation)
