"""The ``annotation`` kind: Γ+ and Γ− of a pool, the pair records, and the ground truth kept apart."""

from __future__ import annotations

import json
from dataclasses import dataclass

from vpil_data.errors import InputError
from vpil_data.formats.tables import read_table, rows
from vpil_data.kinds.base import Kind, Metrics
from vpil_data.kinds.pool import Pool, Transitions

GAMMA_FILE = "gamma.parquet"
PAIRS_FILE = "pairs.parquet"
TRUTH_FILE = "truth.json"


@dataclass
class Gamma:
    """What an estimator or learner may see: Γ+ and Γ− transitions, nothing else."""

    plus: Transitions
    minus: Transitions
    plus_episodes: list[int]
    minus_episodes: list[int]


@dataclass(frozen=True)
class AnnotationMetrics(Metrics):
    """What annotate records: the sizes of Γ±, the pairs decided and tied, who labelled them.

    ``annotator_agreement`` (Cohen's κ of every two annotators, :mod:`vpil_data.agreement`) is
    there only where several human label files were combined.
    """

    gamma_plus: int
    gamma_minus: int
    pairs: int
    decided_pairs: int
    tied_pairs: int
    source: str
    annotator_agreement: list[dict] | None = None


@dataclass(frozen=True)
class Annotation(Kind[AnnotationMetrics]):
    KIND = "annotation"
    SUFFIX = "-annotation"
    METRICS = AnnotationMetrics
    WITHHOLDABLE = (TRUTH_FILE,)

    @property
    def alpha(self) -> float | None:
        """The α the annotation was simulated with (None for human labels)."""
        return self.config.get("alpha")

    def pool(self) -> Pool:
        """The pool the annotation was drawn from."""
        return self.input(Pool)

    def gamma_episodes(self) -> tuple[list[int], list[int]]:
        """The pool episode ids of Γ+ and of Γ− (an id may repeat: each copy is a trajectory)."""
        table = rows(read_table(self.file(GAMMA_FILE), "gamma"))
        return ([r["episode_id"] for r in table if r["side"] == "plus"],
                [r["episode_id"] for r in table if r["side"] == "minus"])

    def pairs(self) -> list[dict]:
        """The pair records: per pair ``left``, ``right``, ``verdict`` (``left``, ``right`` or
        ``tie``), ``plus_id``, ``minus_id`` and ``annotator``; empty in the expected modes. What
        the annotator said, not the truth."""
        return rows(read_table(self.file(PAIRS_FILE), "pairs"))

    def gamma(self) -> Gamma:
        """Γ+ and Γ− transitions from the pool; never reads the ground truth."""
        pool = self.pool()
        plus_ids, minus_ids = self.gamma_episodes()
        return Gamma(pool.transitions(plus_ids), pool.transitions(minus_ids), plus_ids, minus_ids)

    def truth(self) -> dict:
        """The ground truth: for evaluation and the expert skyline only."""
        if not (self.path / TRUTH_FILE).is_file():
            raise InputError(f"annotation {self.ref} has lost its ground truth file {TRUTH_FILE}")
        return json.loads(self.file(TRUTH_FILE).read_text())
