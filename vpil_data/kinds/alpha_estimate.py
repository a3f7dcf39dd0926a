"""The ``alpha-estimate`` kind: α̂ from Γ± alone, per direction, with its interval and warnings."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from vpil_data.kinds.annotation import Annotation
from vpil_data.kinds.base import Kind

ESTIMATE_FILE = "estimate.json"
TRACE_FILE = "trace.parquet"


@dataclass(frozen=True)
class AlphaEstimate(Kind):
    KIND = "alpha-estimate"
    SUFFIX = "-alpha"

    @property
    def alpha(self) -> float:
        """The reported α̂ (the first direction's)."""
        return float(self.metrics["alpha"])

    @property
    def interval(self) -> list[float] | None:
        return self.metrics.get("alpha_interval")

    @property
    def flags(self) -> list[str]:
        """Warnings on the estimate, each a sentence that says what to do."""
        return self.metrics.get("flags", [])

    @property
    def protocol(self) -> str:
        """The named estimate-alpha setting that made α̂ (artifacts from before protocols: ``measured``)."""
        return self.config.get("protocol", "measured")

    def annotation(self) -> Annotation:
        return self.input(Annotation)

    def results(self) -> list[dict[str, Any]]:
        """Per direction: α̂, β̂, the interval and the per-iteration trace."""
        return json.loads(self.file(ESTIMATE_FILE).read_text())
ALPHA_PLOT = "alpha.png"
