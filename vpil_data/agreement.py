"""Agreement between human annotators of one pool: Cohen's κ on the pairs two of them share.

For two annotators and the n pairs both labelled, every verdict read in one orientation
of its pair (the smaller episode id on the left), over the categories left, right, tie:

    p_o = (pairs given the same verdict) / n,
    p_e = Σ_k p_1(k) p_2(k), with p_i(k) the fraction of the n pairs annotator i called k,
    κ = (p_o − p_e) / (1 − p_e).

κ = 1 is full agreement, 0 what two annotators with these marginals would reach by chance,
negative worse than chance (−1 when two balanced annotators always disagree). p_e = 1 only
when both gave one and the same verdict on every shared pair, so p_o = 1 too and κ is 0/0;
it is reported as 1 (they agree on all; nothing was left to chance that they did not). With
no shared pair p_o, p_e and κ are None. numpy only (scipy is not a dependency).
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import Any, Sequence

import numpy as np

from vpil_data.formats.labels import VERDICTS, LabelFile


@dataclass(frozen=True)
class Agreement:
    """Cohen's κ of two annotators on the pairs both labelled.

    Attributes:
        annotators: the two annotators' names.
        shared_pairs: n, the pairs both labelled.
        observed: p_o, the fraction of shared pairs with the same verdict (None when n = 0).
        chance: p_e, the agreement expected from the two marginals (None when n = 0).
        kappa: Cohen's κ (1 when p_e = 1, None when n = 0).
    """

    annotators: tuple[str, str]
    shared_pairs: int
    observed: float | None
    chance: float | None
    kappa: float | None

    def as_metrics(self) -> dict[str, Any]:
        """As the annotation manifest's metrics record it (``annotator_agreement``)."""
        return {"annotators": list(self.annotators), "shared_pairs": self.shared_pairs,
                "observed_agreement": self.observed, "chance_agreement": self.chance, "kappa": self.kappa}


def cohen_kappa(first: Sequence[str], second: Sequence[str],
                categories: Sequence[str] = VERDICTS) -> tuple[float | None, float | None, float | None]:
    """Cohen's κ of two raters over the same items.

    :param first: the first rater's category per item.
    :param second: the second rater's category per item, in the same item order.
    :param categories: every category a rater may give.
    :return: ``(p_o, p_e, κ)``; κ = 1 when p_e = 1 (see the module docstring); all None
        for no items.
    """
    if len(first) != len(second):
        raise ValueError(f"{len(first)} and {len(second)} ratings: the raters must rate the same items")
    n = len(first)
    if n == 0:
        return None, None, None
    index = {category: k for k, category in enumerate(categories)}
    table = np.zeros((len(categories), len(categories)), dtype=np.int64)  # counts, so p_e = 1 is tested exactly
    np.add.at(table, ([index[c] for c in first], [index[c] for c in second]), 1)
    agreed = int(np.trace(table))  # n p_o
    chance_count = int(table.sum(axis=1) @ table.sum(axis=0))  # n² p_e
    if chance_count == n**2:
        return agreed / n, 1.0, 1.0
    # κ in whole counts, (n² p_o − n² p_e) / (n² − n² p_e): one rounding, so 1/2 is 0.5
    return agreed / n, chance_count / n**2, (n * agreed - chance_count) / (n**2 - chance_count)


def pairwise_agreement(files: Sequence[LabelFile]) -> list[Agreement]:
    """Cohen's κ between every two annotators, on the pairs both labelled (in either orientation).

    :param files: one annotator's file each (:func:`vpil_data.formats.labels.read_label_files`).
    :return: one :class:`Agreement` per two files, in file order; those sharing no pair too.
    """
    agreements = []
    for one, other in combinations(files, 2):
        by_pair = {label.pair: label for label in other.labels}
        shared = [(label, by_pair[label.pair]) for label in one.labels if label.pair in by_pair]
        first = [a.verdict_with_left(a.pair[0]) for a, _ in shared]
        second = [b.verdict_with_left(b.pair[0]) for _, b in shared]
        agreements.append(Agreement((one.annotator, other.annotator), len(shared), *cohen_kappa(first, second)))
    return agreements
