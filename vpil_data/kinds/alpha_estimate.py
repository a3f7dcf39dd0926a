"""The ``alpha-estimate`` kind: α̂ from Γ± alone, per direction, with its interval and warnings."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from vpil_data.kinds.annotation import Annotation
from vpil_data.kinds.base import Kind, Metrics

ESTIMATE_FILE = "estimate.json"
TRACE_FILE = "trace.parquet"


@dataclass(frozen=True)
class AlphaEstimateMetrics(Metrics):
    """What estimate-alpha records: α̂ of the first direction with its interval, β̂ and warnings,
    and α̂ of each direction run (``alpha_under``, ``alpha_over``)."""

    alpha: float
    alpha_interval: list[float] | None = None
    flags: list[str] = dataclasses.field(default_factory=list)
    direction: str | None = None
    beta: float | None = None
    clipped: bool | None = None
    held_out_auc: float | None = None
    alpha_under: float | None = None
    alpha_over: float | None = None
    wall_time_s: float | None = None

    def alpha_of(self, direction: str) -> float | None:
        """α̂ of one direction (``under`` or ``over``); None if that direction was not run."""
        return {"under": self.alpha_under, "over": self.alpha_over}[direction]


@dataclass(frozen=True)
class AlphaEstimate(Kind[AlphaEstimateMetrics]):
    KIND = "alpha-estimate"
    SUFFIX = "-alpha"
    METRICS = AlphaEstimateMetrics

    @property
    def alpha(self) -> float:
        """The reported α̂ (the first direction's)."""
        return float(self.metrics.alpha)

    @property
    def interval(self) -> list[float] | None:
        return self.metrics.alpha_interval

    @property
    def flags(self) -> list[str]:
        """Warnings on the estimate, each a sentence that says what to do."""
        return self.metrics.flags

    @property
    def protocol(self) -> str:
        """The named estimate-alpha setting that made α̂ (artifacts from before protocols: ``measured``)."""
        return self.config.get("protocol", "measured")

    @property
    def provenance(self) -> dict[str, Any]:
        """What a policy trained on α̂ records of it: the protocol, the interval and the warnings."""
        return {"alpha_protocol": self.protocol, "alpha_interval": self.interval, "alpha_flags": self.flags}

    def annotation(self) -> Annotation:
        return self.input(Annotation)

    def results(self) -> list[dict[str, Any]]:
        """Per direction: α̂, β̂, the interval and the per-iteration trace."""
        return json.loads(self.file(ESTIMATE_FILE).read_text())
ALPHA_PLOT = "alpha.png"
