"""The ``alpha-estimate`` kind: α̂ with its interval and warnings, from the pair count or from
Algorithm 1 on Γ± alone (per direction)."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from vpil_data.kinds.annotation import Annotation
from vpil_data.kinds.base import Kind, Metrics

ESTIMATE_FILE = "estimate.json"
TRACE_FILE = "trace.parquet"
PAIR_COUNT_FILE = "pair_count.json"
ERROR_COST = ("what an α̂ error costs (docs/benchmarks.md, \"What an α̂ error costs\"): COMPILER on Hopper at α = 0.3, "
              "500,000 steps, 3 seeds, reached 0.99-1.00 of the expert tier given α − 0.1 up to α + 0.2, and 0.60 "
              "given α − 0.2 (one seed in three at 0.08): an α̂ too low is the costly error; check a flagged α̂ "
              "before trusting what is trained on it")
"""The guidance `vpil train` prints beside a flagged α̂: measured, so a user knows when a flag matters."""


@dataclass(frozen=True)
class AlphaEstimateMetrics(Metrics):
    """What estimate-alpha records: α̂ with its interval and warnings, the estimator that made it
    (``pairs`` or an Algorithm 1 one), and, from Algorithm 1, β̂ of the first direction and α̂ of
    each direction run (``alpha_under``, ``alpha_over``), from the pair count the pairs it counted.
    ``held_out_auc`` is Γ+ against Γ− (Algorithm 1) or the decided pairs' two sides (pairs)."""

    alpha: float
    alpha_interval: list[float] | None = None
    flags: list[str] = dataclasses.field(default_factory=list)
    direction: str | None = None
    beta: float | None = None
    clipped: bool | None = None
    held_out_auc: float | None = None
    alpha_under: float | None = None
    alpha_over: float | None = None
    estimator: str | None = None
    decided_pairs: int | None = None
    tied_pairs: int | None = None
    tied_expert_pairs: int | None = None
    guess: bool | None = None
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
    def is_guess(self) -> bool:
        """Whether the estimate calls itself a guess: clipped, or its classifier barely separated
        what it had to (older artifacts, which did not say: clipped)."""
        return bool(self.metrics.guess if self.metrics.guess is not None else self.metrics.clipped)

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

    @property
    def estimator(self) -> str:
        """The estimator that made α̂: ``pairs`` or an Algorithm 1 one (before ``auto``: the config's)."""
        return self.metrics.estimator or self.config["estimator"]

    def results(self) -> list[dict[str, Any]]:
        """Algorithm 1's results per direction (α̂, β̂, the interval, the per-iteration trace);
        empty for the pair count."""
        if self.estimator == "pairs":
            return []
        return json.loads(self.file(ESTIMATE_FILE).read_text())

    def pair_count(self) -> dict[str, Any] | None:
        """The pair count's result (:func:`vpil_data.mpe.pair_count.estimate`); None for Algorithm 1."""
        if self.estimator != "pairs":
            return None
        return json.loads(self.file(PAIR_COUNT_FILE).read_text())
ALPHA_PLOT = "alpha.png"
