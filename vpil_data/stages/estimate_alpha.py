"""Stage: estimate the expert ratio α of an annotation from its Γ+ and Γ− alone (COMPILER-E).

The algorithm, the paper's Algorithm 1, is :mod:`vpil_data.mpe.algorithm1`, on arrays; this
stage resolves the annotation, hands its Γ± over as arrays (:func:`gamma_sides`) with the
config's knobs (:meth:`EstimateAlphaConfig.settings`), and writes the ``alpha-estimate``
artifact: the per-direction results, the per-iteration trace, a plot and the flags.

Where the annotation records its pairs (pairwise annotations, human labels) the default
estimator, ``auto``, counts them (:mod:`vpil_data.mpe.pair_count`: the decided pairs hold one
expert each, a classifier trained on them counts the ties between two experts), since
Algorithm 1 on Γ± alone has a heavy tail there (docs/benchmarks.md, "α̂ on pairwise
annotations"); elsewhere (the paper's expected protocol) ``auto`` is Algorithm 1 with BBE.

Algorithm 1's defaults score whole trajectories (``score_level="episode"``) in one iteration,
because whole-trajectory selection moved later estimates away from α on Hopper. Two named
settings (:data:`PROTOCOLS`, :func:`protocol_config`): ``measured``, these defaults, the
most accurate in docs/benchmarks.md, and ``paper``, Algorithm 1 as the paper prints it
(BBE on per-transition scores, three iterations of its selection, its SGD classifier
training), which never reads the pairs.

Only :meth:`vpil_data.kinds.Annotation.gamma` and :meth:`~vpil_data.kinds.Annotation.pairs`
(what the annotator said of each pair) feed this stage: it never reads the ground truth.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from vpil_data.artifacts.store import Draft, Store
from vpil_data.errors import InputError
from vpil_data.formats.tables import write_table
from vpil_data.kinds import AlphaEstimate, Annotation, Gamma
from vpil_data.kinds.alpha_estimate import ALPHA_PLOT, ESTIMATE_FILE, PAIR_COUNT_FILE, TRACE_FILE
from vpil_data.mpe import ESTIMATORS, pair_count
from vpil_data.mpe.algorithm1 import SCORE_LEVELS, SELECTIONS, AlphaSettings, GammaSide, alpha_flags, estimate, is_guess
from vpil_data.mpe.classifier import ClassifierConfig
from vpil_data.mpe.pair_count import PAIR_CLASSIFIER, PairCountSettings, PairRecords
from vpil_data.report import plots
from vpil_data.stages.base import Progress, StageResult, config_dict, find_or_create, no_progress

PAPER_CLASSIFIER = ClassifierConfig(optimizer="sgd-paper", batch_size=1024, max_epochs=1000)
"""The paper's classifier training (section 6): SGD from lr 5e-4 decayed ×0.99 per step, batch
1024, 1,000 epochs; the validation early stopping stays on as a guard (the paper has none)."""

AUTO, PAIRS = "auto", "pairs"
ESTIMATOR_CHOICES = (AUTO, PAIRS, *ESTIMATORS)
"""``--estimator``: ``pairs`` (the pair count), an Algorithm 1 estimator, or ``auto`` (the pair
count where the annotation records pairs, else Algorithm 1 with BBE)."""

PROTOCOLS: Mapping[str, Mapping[str, Any]] = {
    # today's measured-best: the config's own defaults (the pair count where there are pairs; else
    # one score per trajectory, one iteration, Adam)
    "measured": {},
    # Algorithm 1 as printed: BBE on per-transition scores, the paper selection over 3 iterations, SGD
    "paper": {"estimator": "bbe", "score_level": "transition", "iterations": 3, "selection": "paper",
              "classifier": PAPER_CLASSIFIER},
}
"""Named settings of estimate-alpha: what each changes from :class:`EstimateAlphaConfig`'s defaults."""


@dataclass(frozen=True)
class EstimateAlphaConfig:
    """Settings of ``vpil estimate-alpha``.

    Attributes:
        annotation: ref of the annotation artifact.
        estimator: ``auto`` (the pair count where the annotation records pairs, else
            ``bbe``), ``pairs`` (the pair count, :mod:`vpil_data.mpe.pair_count`), or one of
            Algorithm 1's mixture-proportion estimators on Γ± alone: ``bbe``,
            ``bbe-reference``, ``km1``, ``km2``, ``en``. (Directions, iterations, selection,
            score level, classifier and bootstrap are Algorithm 1's settings.)
        directions: ``("under",)``, ``("over",)`` or both; the first is the reported α̂.
        iterations: I, rounds of classifier training and data selection.
        folds: cross-fitting folds: episodes are split into this many folds and each fold
            is scored by a classifier trained on the others, so every episode gets a
            held-out score (one fixed held-out split would leave the estimate at the
            mercy of how many experts happen to land in it).
        selection: data-selection schedule, ``paper`` or ``reference`` (:mod:`vpil_data.mpe.algorithm1`).
        per_episode: transitions drawn from each trajectory, so each weighs the same (an
            episode drawn twice into a side is two trajectories and draws twice); 0 uses
            every transition as it is (per-transition proportions).
        score_level: ``transition`` (Algorithm 1: the estimator sees every (s, a) score) or
            ``episode`` (one score per trajectory, the mean of its transitions';
            :mod:`vpil_data.mpe.algorithm1`).
        classifier: the Γ+ vs Γ− classifier.
        bootstrap_resamples: resamples of Algorithm 1's α̂ interval
            (:func:`vpil_data.mpe.algorithm1.bootstrap_interval`); 0 reports none. (The pair
            count's interval is a normal one: :func:`vpil_data.mpe.pair_count.count_interval`.)
        pair_classifier: the pair count's classifier of the decided pairs' two sides.
        protocol: the named setting (:data:`PROTOCOLS`) the other fields started from, so
            the manifest says which made α̂; the fields are what ran (see
            :func:`protocol_config`).
        seed: seeds the split, the subsets, the classifier and the bootstrap.
        name: the artifact's name (default: the annotation's name ending in ``-alpha``).
    """

    annotation: str
    estimator: str = field(default=AUTO, metadata={"choices": ESTIMATOR_CHOICES})
    directions: tuple[str, ...] = ("under",)
    iterations: int = 1
    folds: int = 2
    selection: str = field(default="paper", metadata={"choices": SELECTIONS})
    per_episode: int = 200
    score_level: str = field(default="episode", metadata={"choices": SCORE_LEVELS})
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    bootstrap_resamples: int = 200
    pair_classifier: ClassifierConfig = field(default_factory=lambda: PAIR_CLASSIFIER)
    protocol: str = field(default="measured", metadata={"choices": tuple(PROTOCOLS)})
    seed: int = 0
    name: str | None = None

    def validate(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise InputError(f"unknown protocol {self.protocol!r}: choose from {', '.join(PROTOCOLS)}")
        if self.estimator not in ESTIMATOR_CHOICES:
            raise InputError(f"unknown estimator {self.estimator!r}: choose from {', '.join(ESTIMATOR_CHOICES)}")
        self.settings().validate()
        self.pair_classifier.validate()

    def estimator_for(self, has_pairs: bool) -> str:
        """The estimator that runs on an annotation with (or without) pair records: ``auto`` resolved."""
        if self.estimator == AUTO:
            return PAIRS if has_pairs else "bbe"
        return self.estimator

    def settings(self) -> AlphaSettings:
        """Algorithm 1's knobs: the fields of the same names (``auto`` and ``pairs`` run Algorithm 1
        with BBE where they fall back to it)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(AlphaSettings)}
        return AlphaSettings(**values | {"estimator": self.estimator if self.estimator in ESTIMATORS else "bbe"})

    def pair_count_settings(self) -> PairCountSettings:
        """The pair count's knobs: Algorithm 1's folds, rows per episode and seed, its own classifier."""
        return PairCountSettings(self.folds, self.per_episode, self.pair_classifier, self.seed)


_CLASSIFIER_FIELDS = frozenset(f.name for f in dataclasses.fields(ClassifierConfig))
_OVERRIDABLE = frozenset(f.name for f in dataclasses.fields(EstimateAlphaConfig)) - {"annotation", "protocol", "seed"}


def protocol_config(protocol: str, annotation: str, seed: int = 0, **overrides: Any) -> EstimateAlphaConfig:
    """The config of a named protocol (:data:`PROTOCOLS`), with ``overrides`` on top.

    Args:
        protocol: ``measured`` or ``paper``.
        annotation: ref of the annotation artifact.
        seed: the config's seed.
        overrides: fields of :class:`EstimateAlphaConfig` or of its
            :class:`~vpil_data.mpe.classifier.ClassifierConfig` (``optimizer=...``), set
            over the protocol's values; a ``None`` leaves the protocol's value (what a CLI
            flag not given passes).

    Raises:
        InputError: an unknown protocol or setting.
    """
    if protocol not in PROTOCOLS:
        raise InputError(f"unknown protocol {protocol!r}: choose from {', '.join(PROTOCOLS)}")
    given = {key: value for key, value in overrides.items() if value is not None}
    unknown = sorted(set(given) - _OVERRIDABLE - _CLASSIFIER_FIELDS)
    if unknown:
        raise InputError(f"unknown estimate-alpha setting(s): {', '.join(unknown)}")
    settings = {**PROTOCOLS[protocol], **{k: v for k, v in given.items() if k in _OVERRIDABLE}}
    classifier = dataclasses.replace(settings.pop("classifier", ClassifierConfig()),
                                     **{k: v for k, v in given.items() if k in _CLASSIFIER_FIELDS})
    return EstimateAlphaConfig(annotation, classifier=classifier, protocol=protocol, seed=seed, **settings)


def protocol_value(protocol: str, setting: str) -> Any:
    """The value ``protocol`` gives ``setting`` (a config or classifier field), for help texts."""
    config = protocol_config(protocol, "")
    return getattr(config.classifier if setting in _CLASSIFIER_FIELDS else config, setting)


def gamma_sides(gamma: Gamma) -> tuple[GammaSide, GammaSide]:
    """Γ+ and Γ− as the arrays Algorithm 1 reads: concat(s, a), episode ids, trajectory numbers."""
    plus, minus = (GammaSide(t.features(), t.episode_ids, t.trajectories) for t in (gamma.plus, gamma.minus))
    return plus, minus


def pair_records(annotation: Annotation) -> PairRecords:
    """The annotation's pairs as the pair count reads them (what the annotator said, no truth)."""
    pairs = annotation.pairs()
    return PairRecords(np.array([p["plus_id"] for p in pairs], dtype=np.int64),
                       np.array([p["minus_id"] for p in pairs], dtype=np.int64),
                       np.array([p["verdict"] != "tie" for p in pairs], dtype=bool))


def run(config: EstimateAlphaConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Estimate α; write an ``alpha-estimate`` artifact: the pair count or Algorithm 1's
    per-direction results and trace, a plot, the flags."""
    config.validate()
    annotation = Annotation.resolve(store, config.annotation)
    pairs = pair_records(annotation)
    estimator = config.estimator_for(len(pairs.decided) > 0)
    if estimator == PAIRS and not len(pairs.decided):
        raise InputError(f"annotation {annotation.ref} records no pairs ({annotation.config.get('mode')} mode): "
                         "estimate from Γ± alone with --estimator bbe")
    name = config.name or annotation.child_name(AlphaEstimate.SUFFIX)
    # the pair count's classifier came later: at its default, Algorithm 1's estimates keep their fingerprints
    plain = config_dict(config, left_out_when_default=("pair_classifier",)) | {"annotation": annotation.ref,
                                                                                  "name": name}

    def write(draft: Draft) -> None:
        start = time.perf_counter()
        gamma = annotation.gamma()
        write_estimate = _write_pair_count if estimator == PAIRS else _write_algorithm1
        write_estimate(draft, gamma, pairs, config, progress)
        draft.metrics.update({
            "estimator": estimator, "protocol": config.protocol,
            "gamma_plus_transitions": len(gamma.plus.steps), "gamma_minus_transitions": len(gamma.minus.steps),
            # in the manifest only: data files stay byte-reproducible
            "wall_time_s": round(time.perf_counter() - start, 2),
        })

    return find_or_create(store, AlphaEstimate, name, plain, [annotation], write, force)


def _write_pair_count(draft: Draft, gamma: Gamma, pairs: PairRecords, config: EstimateAlphaConfig,
                      progress: Progress) -> None:
    result = pair_count.estimate(*gamma_sides(gamma), pairs, config.pair_count_settings())
    progress("α̂ pairs", 1, 1, alpha=result["alpha"])
    (draft.path / PAIR_COUNT_FILE).write_text(json.dumps(result, indent=1, sort_keys=True, default=float) + "\n")
    plots.pair_count_scores(draft.path / ALPHA_PLOT, result, pairs)
    draft.metrics.update({
        "alpha": result["alpha"], "alpha_interval": result["alpha_interval"], "clipped": result["clipped"],
        "held_out_auc": result["held_out_auc"], "decided_pairs": result["decided"], "tied_pairs": result["tied"],
        "tied_expert_pairs": result["tied_expert_pairs"], "flags": pair_count.pair_flags(result),
        "guess": pair_count.is_guess(result),
    })


def _write_algorithm1(draft: Draft, gamma: Gamma, pairs: PairRecords, config: EstimateAlphaConfig,
                      progress: Progress) -> None:
    results = estimate(*gamma_sides(gamma), config.settings(), progress)
    (draft.path / ESTIMATE_FILE).write_text(json.dumps(results, indent=1, sort_keys=True, default=float) + "\n")
    write_table(draft.path / TRACE_FILE, "alpha-trace", {
        column: [step[key] for r in results for step in r["trace"]] if key else
        [r["direction"] for r in results for _ in r["trace"]]
        for column, key in (("direction", None), ("iteration", "iteration"), ("alpha", "alpha"), ("beta", "beta"),
                            ("train_plus", "train_plus"), ("train_minus", "train_minus"),
                            ("validation_accuracy", "validation_accuracy"), ("held_out_auc", "held_out_auc"))
    })
    plots.alpha_trace(draft.path / ALPHA_PLOT, results, config.settings().estimator)
    draft.metrics.update({
        "alpha": results[0]["alpha"], "beta": results[0]["beta"], "direction": results[0]["direction"],
        "clipped": results[0]["clipped"], "alpha_interval": results[0]["alpha_interval"],
        "held_out_auc": results[0]["trace"][0]["held_out_auc"],
        **{f"alpha_{r['direction']}": r["alpha"] for r in results},
        "flags": alpha_flags(results), "guess": is_guess(results),
    })
