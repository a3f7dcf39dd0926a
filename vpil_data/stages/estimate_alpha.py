"""Stage: estimate the expert ratio α of an annotation from its Γ+ and Γ− alone (COMPILER-E).

The algorithm, the paper's Algorithm 1, is :mod:`vpil_data.mpe.algorithm1`, on arrays; this
stage resolves the annotation, hands its Γ± over as arrays (:func:`gamma_sides`) with the
config's knobs (:meth:`EstimateAlphaConfig.settings`), and writes the ``alpha-estimate``
artifact: the per-direction results, the per-iteration trace, a plot and the flags.

The defaults score whole trajectories (``score_level="episode"``) in one iteration,
because whole-trajectory selection moved later estimates away from α on Hopper. Two named
settings (:data:`PROTOCOLS`, :func:`protocol_config`): ``measured``, these defaults, the
most accurate in docs/benchmarks.md, and ``paper``, Algorithm 1 as the paper prints it
(per-transition scores, three iterations of its selection, its SGD classifier training).

Only :meth:`vpil_data.kinds.Annotation.gamma` feeds this stage: it never reads the ground
truth.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

from vpil_data.artifacts.store import Draft, Store
from vpil_data.errors import InputError
from vpil_data.formats.tables import write_table
from vpil_data.kinds import AlphaEstimate, Annotation, Gamma
from vpil_data.kinds.alpha_estimate import ALPHA_PLOT, ESTIMATE_FILE, TRACE_FILE
from vpil_data.mpe import ESTIMATORS
from vpil_data.mpe.algorithm1 import SCORE_LEVELS, SELECTIONS, AlphaSettings, GammaSide, alpha_flags, estimate
from vpil_data.mpe.classifier import ClassifierConfig
from vpil_data.report import plots
from vpil_data.stages.base import Progress, StageResult, config_dict, find_or_create, no_progress

PAPER_CLASSIFIER = ClassifierConfig(optimizer="sgd-paper", batch_size=1024, max_epochs=1000)
"""The paper's classifier training (section 6): SGD from lr 5e-4 decayed ×0.99 per step, batch
1024, 1,000 epochs; the validation early stopping stays on as a guard (the paper has none)."""

PROTOCOLS: Mapping[str, Mapping[str, Any]] = {
    # today's measured-best: the config's own defaults (one score per trajectory, one iteration, Adam)
    "measured": {},
    # Algorithm 1 as printed: per-transition scores, the paper selection over 3 iterations, SGD
    "paper": {"score_level": "transition", "iterations": 3, "selection": "paper", "classifier": PAPER_CLASSIFIER},
}
"""Named settings of estimate-alpha: what each changes from :class:`EstimateAlphaConfig`'s defaults."""


@dataclass(frozen=True)
class EstimateAlphaConfig:
    """Settings of ``vpil estimate-alpha``.

    Attributes:
        annotation: ref of the annotation artifact.
        estimator: mixture-proportion estimator, a key of :data:`vpil_data.mpe.ESTIMATORS`
            (``bbe``, ``bbe-reference``, ``km1``, ``km2``, ``en``).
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
        bootstrap_resamples: resamples of the α̂ interval
            (:func:`vpil_data.mpe.algorithm1.bootstrap_interval`); 0 reports none.
        protocol: the named setting (:data:`PROTOCOLS`) the other fields started from, so
            the manifest says which made α̂; the fields are what ran (see
            :func:`protocol_config`).
        seed: seeds the split, the subsets, the classifier and the bootstrap.
        name: the artifact's name (default: the annotation's name ending in ``-alpha``).
    """

    annotation: str
    estimator: str = field(default="bbe", metadata={"choices": tuple(ESTIMATORS)})
    directions: tuple[str, ...] = ("under",)
    iterations: int = 1
    folds: int = 2
    selection: str = field(default="paper", metadata={"choices": SELECTIONS})
    per_episode: int = 200
    score_level: str = field(default="episode", metadata={"choices": SCORE_LEVELS})
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    bootstrap_resamples: int = 200
    protocol: str = field(default="measured", metadata={"choices": tuple(PROTOCOLS)})
    seed: int = 0
    name: str | None = None

    def validate(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise InputError(f"unknown protocol {self.protocol!r}: choose from {', '.join(PROTOCOLS)}")
        self.settings().validate()

    def settings(self) -> AlphaSettings:
        """Algorithm 1's knobs: the fields of the same names (all but annotation, protocol and name)."""
        return AlphaSettings(**{f.name: getattr(self, f.name) for f in dataclasses.fields(AlphaSettings)})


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


def run(config: EstimateAlphaConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Estimate α; write an ``alpha-estimate`` artifact with the per-iteration trace and a plot."""
    config.validate()
    annotation = Annotation.resolve(store, config.annotation)
    name = config.name or annotation.child_name(AlphaEstimate.SUFFIX)
    plain = config_dict(config) | {"annotation": annotation.ref, "name": name}

    def write(draft: Draft) -> None:
        start = time.perf_counter()
        gamma = annotation.gamma()
        results = estimate(*gamma_sides(gamma), config.settings(), progress)
        seconds = time.perf_counter() - start  # in the manifest only: data files stay byte-reproducible
        (draft.path / ESTIMATE_FILE).write_text(json.dumps(results, indent=1, sort_keys=True, default=float) + "\n")
        write_table(draft.path / TRACE_FILE, "alpha-trace", {
            column: [step[key] for r in results for step in r["trace"]] if key else
            [r["direction"] for r in results for _ in r["trace"]]
            for column, key in (("direction", None), ("iteration", "iteration"), ("alpha", "alpha"), ("beta", "beta"),
                                ("train_plus", "train_plus"), ("train_minus", "train_minus"),
                                ("validation_accuracy", "validation_accuracy"), ("held_out_auc", "held_out_auc"))
        })
        plots.alpha_trace(draft.path / ALPHA_PLOT, results, config.estimator)
        draft.metrics.update({
            "alpha": results[0]["alpha"], "beta": results[0]["beta"], "direction": results[0]["direction"],
            "clipped": results[0]["clipped"], "alpha_interval": results[0]["alpha_interval"],
            "held_out_auc": results[0]["trace"][0]["held_out_auc"], "protocol": config.protocol,
            **{f"alpha_{r['direction']}": r["alpha"] for r in results},
            "flags": alpha_flags(results),
            "gamma_plus_transitions": len(gamma.plus.steps), "gamma_minus_transitions": len(gamma.minus.steps),
            "wall_time_s": round(seconds, 2),
        })

    return find_or_create(store, AlphaEstimate, name, plain, [annotation], write, force)
