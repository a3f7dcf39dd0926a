"""vpil's public Python API: each stage as a function of keyword arguments, returning its typed artifact.

The command line is a thin layer over this module. A whole chain, as ``vpil demo`` runs it::

    from vpil_data import api as vpil

    store = vpil.Store("vpil-store")
    demonstrators = vpil.train_demonstrators(store, env_id="InvertedPendulum-v5", steps=60_000)
    pool = vpil.collect(store, demonstrators=demonstrators, episodes=50)
    annotation = vpil.annotate(store, pool=pool, alpha=0.2)
    estimate = vpil.estimate_alpha(store, annotation=annotation)
    policy = vpil.train(store, annotation=annotation, method="compiler-e", alpha_estimate=estimate)
    print(estimate.alpha, policy.metrics.final_normalised_return)

Every keyword beyond ``store``, ``progress`` and ``force`` is a field of the stage's config
dataclass (:class:`CollectConfig`, :class:`AnnotateConfig`, …), with the default and the
meaning documented there; an input may be given as a ref (``"hopper-pool@1"``) or as the
artifact itself. A stage whose config and inputs made an artifact before returns that
artifact (``force=True`` makes a new version). Bad input raises
:class:`~vpil_data.errors.InputError` with a one-line message.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any, Callable, Sequence

from vpil_data import builtin
from vpil_data.artifacts.store import KINDS, Artifact, Store, slug
from vpil_data.errors import InputError
from vpil_data.formats.mcap_scene import McapScene
from vpil_data.imitation import objectives as _objectives
from vpil_data.imitation import registry as _registry
from vpil_data.imitation.method import ESTIMATED as _ESTIMATED
from vpil_data.imitation.method import Method
from vpil_data.imitation.registry import register as register_method
from vpil_data.kinds import AlphaEstimate, Annotation, Demonstrators, Occupancy, Policy, PolicyMetrics, Pool
from vpil_data.envs.spec import PHYSICS
from vpil_data.label.serve import LabelServeConfig
from vpil_data.label.serve import serve as serve_labels
from vpil_data.mpe.algorithm1 import DIRECTIONS
from vpil_data.rl.ppo import PRESETS as _PRESETS
from vpil_data.rl.ppo import preset as ppo_preset
from vpil_data.stages import annotate as _annotate
from vpil_data.stages import collect as _collect
from vpil_data.stages import demonstrators as _demonstrators
from vpil_data.stages import estimate_alpha as _estimate_alpha
from vpil_data.stages import evaluate as _evaluate
from vpil_data.stages import export as _export
from vpil_data.stages import occupancy as _occupancy
from vpil_data.stages import train as _train
from vpil_data.stages.annotate import AnnotateConfig
from vpil_data.stages.base import Progress, StageResult, check_seeds, no_progress
from vpil_data.stages.collect import CollectConfig
from vpil_data.stages.demonstrators import DemonstratorsConfig, parse_fractions
from vpil_data.stages.estimate_alpha import EstimateAlphaConfig, protocol_value
from vpil_data.stages.estimate_alpha import PROTOCOLS as _PROTOCOLS
from vpil_data.stages.estimate_alpha import protocol_config as estimate_alpha_config
from vpil_data.stages.occupancy import OccupancyConfig
from vpil_data.stages.base import Diverged
from vpil_data.stages.train import TrainConfig

__all__ = [
    "AlphaEstimate", "AnnotateConfig", "Annotation", "CollectConfig", "Demonstrators", "DemonstratorsConfig",
    "EstimateAlphaConfig", "McapScene", "Occupancy", "OccupancyConfig", "Policy", "PolicyMetrics", "Pool", "Store", "TrainConfig", "annotate",
    "collect", "estimate_alpha", "evaluate", "export", "occupancy", "run", "train", "train_demonstrators",
    "run_seeds", "train_together", "prepare_together", "Diverged",
    "DIRECTIONS", "KINDS", "PPO_PRESETS", "PROTOCOLS", "default_samplings", "estimate_alpha_config",
    "export_pairs", "parse_fractions", "ppo_preset", "protocol_value", "LabelServeConfig", "serve_labels",
    "demonstrators_for", "Method", "method", "methods", "register_method", "PHYSICS",
]

PROTOCOLS = tuple(_PROTOCOLS)
"""The named estimate-alpha settings (``measured``, ``paper``)."""
PPO_PRESETS = tuple(sorted(_PRESETS))
"""Named PPO settings (:func:`ppo_preset`): ``default`` (CleanRL's), ``reference`` (the COMPILER code's PPO2),
``rl-zoo-hopper``."""


def default_samplings() -> dict[str, str]:
    """How the discriminator draws its samples by default, per group of methods (each objective
    names its own), and under ``--objective reference``."""
    groups: dict[str, list[str]] = {}
    for method in _registry.methods():
        if method.default_sampling is not None:
            groups.setdefault(method.default_sampling, []).append(method.name)
    return {", ".join(names): sampling for sampling, names in groups.items()} | {
        "--objective reference": _objectives.compiler_reference(0.5).sampling}


def methods() -> tuple[Method, ...]:
    """Every training method ``train`` accepts (vpil's own and those registered), each one's record."""
    return _registry.methods()


def method(name: str) -> Method:
    """The record of training method ``name`` (a one-line error naming the choices if there is none)."""
    return _registry.get(name)


StoreLike = Store | str | os.PathLike
Input = str | Artifact


def _store(store: StoreLike) -> Store:
    return store if isinstance(store, Store) else Store(store)


def _ref(value: Input) -> str:
    """An input as the ref string a config holds (an artifact's ``name@version``)."""
    return value.ref if isinstance(value, Artifact) else value


def _with_inputs(config: TrainConfig, store: Store, progress: Progress, continue_saved: bool = False) -> TrainConfig:
    """A config with the artifacts its method's record asks for made first, when not given:
    composition lives here, above the stages.

    - α estimated: an alpha-estimate with ``config.alpha_protocol`` (and the method's
      estimator), seeded by the config's seed;
    - a method that starts from another's run (SSRR: AIRL): that run, of the same annotation,
      seed, budget and learner (:func:`prerequisite_config`; ``continue_saved``: a stopped one
      continues from its checkpoint).
    """
    config.validate()  # bad settings fail before any input is read or α estimated
    method = _registry.get(config.method)
    if method.alpha == _ESTIMATED and config.alpha_estimate is None:
        annotation = Annotation.resolve(store, config.annotation)
        estimate_config = _estimate_alpha.protocol_config(config.alpha_protocol, annotation.ref, seed=config.seed,
                                                          estimator=method.estimators[0] if method.estimators else None)
        estimate = _estimate_alpha.run(estimate_config, store, progress).artifact
        config = dataclasses.replace(config, alpha_estimate=estimate.ref)
    if method.starts_from is not None and config.initial_reward is None:
        initial, = _train.run_seeds([prerequisite_config(config)], store, progress, continue_saved=continue_saved)
        config = dataclasses.replace(config, initial_reward=_prerequisite_ref(config, initial))
    return config


def prerequisite_config(config: TrainConfig) -> TrainConfig:
    """The run a config's method starts from (SSRR: AIRL) when it names none: the same
    annotation, seed, budget, evaluation, learner and discriminator, and of the config's
    optional settings those the first method reads (AIRL's own); the rest at their defaults."""
    first = _registry.get(_registry.get(config.method).starts_from)
    shared = ("env_id", "steps", "eval_every", "eval_episodes", "checkpoint_every", "adversarial", "seed", *first.settings)
    return TrainConfig(config.annotation, first.name, **{key: getattr(config, key) for key in shared})


def _prerequisite_ref(config: TrainConfig, result: StageResult | Diverged) -> str:
    if isinstance(result, Diverged):
        raise InputError(f"the {_registry.get(config.method).starts_from} run that {config.method} starts from "
                         f"diverged: {result}")
    return result.artifact.ref


def _train_stage(config: TrainConfig, store: Store, progress: Progress = no_progress, force: bool = False,
                 resume: bool = False, resume_from: Path | None = None) -> StageResult[Policy]:
    """The train stage, with the artifacts the method starts from made first (:func:`_with_inputs`).

    ``resume`` on a method that starts from another's run (SSRR) continues whichever phase was
    stopped: the first run, or its own (a run stopped in the first phase has no checkpoint of its own yet)."""
    config = _with_inputs(config, store, progress, continue_saved=resume)
    if resume and _registry.get(config.method).starts_from is not None:
        result, = _train.run_seeds([config], store, progress, force, continue_saved=True)
        if isinstance(result, Diverged):
            raise result
        return result
    return _train.run(config, store, progress, force, resume=resume, resume_from=resume_from)


def run_seeds(config: TrainConfig | DemonstratorsConfig, seeds: Sequence[int], store: StoreLike,
              progress: Progress | None = None, force: bool = False, **options: Any) -> list[StageResult | Diverged]:
    """Run ``config``'s stage once per seed, the seeds' learners trained together in one
    process (stacked networks, one set of env workers); each seed's artifact is the one a
    solo run of it makes. For ``vpil train`` and ``vpil demonstrators train``.

    Returns each seed's result, or the :class:`~vpil_data.stages.base.Diverged` error of a
    seed that diverged (the others are written all the same). ``options``, for
    :class:`TrainConfig`: ``resume`` (every seed continues from its checkpoint) or
    ``continue_saved`` (the seeds that have one continue, the others start afresh).
    """
    check_seeds(list(seeds))  # before a prerequisite run starts
    store, progress = _store(store), progress or no_progress
    configs = [dataclasses.replace(config, seed=int(seed)) for seed in seeds]
    if isinstance(config, DemonstratorsConfig):
        return _demonstrators.run_seeds(configs, store, progress, force)
    starts_from = _registry.get(config.method).starts_from
    if starts_from is not None and options.pop("resume", False):  # as _train_stage: either phase may be the stopped one
        options["continue_saved"] = True
    if starts_from is not None and config.initial_reward is None:  # the runs it starts from, seeds together too
        initial = _train.run_seeds([prerequisite_config(c) for c in configs], store, progress,
                                   continue_saved=options.get("continue_saved", False))
        configs = [dataclasses.replace(c, initial_reward=_prerequisite_ref(c, r)) for c, r in zip(configs, initial)]
    configs = [_with_inputs(c, store, progress) for c in configs]
    return _train.run_seeds(configs, store, progress, force, **options)


def prepare_together(configs: Sequence[TrainConfig], store: StoreLike, progress: Progress | None = None,
                     continue_saved: bool = False, max_members: int | None = None) -> list[TrainConfig]:
    """The configs with the inputs their methods ask for made and named (:func:`_with_inputs`),
    the runs that some start from (SSRR: AIRL) trained together first, each once; each config
    is then checked as the train stage will plan it, so a config that cannot start fails here."""
    store, progress = _store(store), progress or no_progress
    configs = list(configs)
    for config in configs:
        config.validate()
    later = [i for i, c in enumerate(configs) if _registry.get(c.method).starts_from is not None and c.initial_reward is None]
    if later:  # the runs they start from, together, each once
        firsts = list(dict.fromkeys(prerequisite_config(configs[i]) for i in later))
        made = dict(zip(firsts, _train.train_together(firsts, store, progress, continue_saved=continue_saved,
                                                      max_members=max_members)))
        for i in later:
            configs[i] = dataclasses.replace(configs[i], initial_reward=_prerequisite_ref(
                configs[i], made[prerequisite_config(configs[i])]))
    configs = [_with_inputs(c, store, progress) for c in configs]
    for config in configs:
        _train.check(config, store)
    return configs


def train_together(configs: Sequence[TrainConfig], store: StoreLike, progress: Progress | None = None,
                   force: bool = False, continue_saved: bool = False, max_members: int | None = None
                   ) -> list[StageResult | Diverged]:
    """Train several train configs together: those of one env and one learner (PPO settings,
    budget, evaluation and checkpoint cadence) as one row, a stacked learner with one set of
    env workers, whatever their methods, annotations, α and seeds. Each artifact is the one
    its config's solo run makes; what a sweep runs per row.

    The inputs each method asks for are made first (α̂ for COMPILER-E, the AIRL run SSRR starts
    from, those trained together too). Returns each config's result, or the
    :class:`~vpil_data.stages.base.Diverged` error of a member that diverged. ``continue_saved``:
    members with a checkpoint continue from it; ``max_members``: the largest row (default:
    what memory allows, :func:`vpil_data.stages.train.row_capacity`).

    Example::

        from vpil_data import api
        configs = [api.TrainConfig(annotation, method, steps=100_000, seed=seed)
                   for annotation in ("hopper-a01@1", "hopper-a03@1") for method in ("compiler", "gail")
                   for seed in range(5)]
        results = api.train_together(configs, "store")
    """
    store = _store(store)
    configs = prepare_together(configs, store, progress, continue_saved, max_members)
    return _train.train_together(configs, store, progress or no_progress, force, continue_saved=continue_saved,
                                 max_members=max_members)


_STAGES: dict[type, Callable[..., StageResult]] = {
    DemonstratorsConfig: _demonstrators.run, CollectConfig: _collect.run, AnnotateConfig: _annotate.run,
    OccupancyConfig: _occupancy.run, EstimateAlphaConfig: _estimate_alpha.run, TrainConfig: _train_stage,
}


def run(config: Any, store: StoreLike, progress: Progress | None = None, force: bool = False,
        **options: Any) -> StageResult:
    """Run the stage a config belongs to; the result says whether the artifact was reused.

    Args:
        config: a stage config (:class:`TrainConfig`, …).
        store: the store, or its folder.
        progress: called with ``(task, completed, total, **fields)`` as the stage goes.
        force: make a new version even if this config and these inputs made one before.
        options: stage options that are not part of the artifact (``resume``, ``resume_from``
            for :class:`TrainConfig`).
    """
    return _STAGES[type(config)](config, _store(store), progress or no_progress, force, **options)


def _artifact(config: Any, store: StoreLike, progress: Progress | None, force: bool, **options: Any):
    return run(config, store, progress, force, **options).artifact


def train_demonstrators(store: StoreLike, *, env_id: str, progress: Progress | None = None, force: bool = False,
                        **settings: Any) -> Demonstrators:
    """Train an RL agent and keep an expert and non-expert tiers (settings: :class:`DemonstratorsConfig`)."""
    return _artifact(DemonstratorsConfig(env_id=env_id, **settings), store, progress, force)


def demonstrators_for(env_id: str, steps: int, seed: int, store: Store, progress: Progress) -> StageResult[Demonstrators]:
    """The shipped demonstrators of ``env_id``, or (for an env none ship for) small PPO ones
    trained with ``steps`` (the demo's and the sweeps' demonstrators, shared by name)."""
    shipped = builtin.ref_for(env_id)
    if shipped is not None:
        return StageResult(Demonstrators.resolve(store, shipped), reused=True)
    return run(DemonstratorsConfig(env_id=env_id, steps=steps, seed=seed, n_checkpoints=30, screen_episodes=8,
                                   eval_episodes=10, name=f"demo-{slug(env_id)}"), store, progress)


def collect(store: StoreLike, *, demonstrators: Input, progress: Progress | None = None, force: bool = False,
            **settings: Any) -> Pool:
    """Roll out a pool from every tier (settings: :class:`CollectConfig`)."""
    return _artifact(CollectConfig(demonstrators=_ref(demonstrators), **settings), store, progress, force)


def annotate(store: StoreLike, *, pool: Input, progress: Progress | None = None, force: bool = False,
             **settings: Any) -> Annotation:
    """Split a pool into Γ+ and Γ− by vague pairwise comparisons (settings: :class:`AnnotateConfig`)."""
    return _artifact(AnnotateConfig(pool=_ref(pool), **settings), store, progress, force)


def occupancy(store: StoreLike, *, annotation: Input, progress: Progress | None = None, force: bool = False,
              **settings: Any) -> Occupancy:
    """Occupancy weights of Γ±, their statistics and Theorem 2's recovery plot (settings: :class:`OccupancyConfig`)."""
    return _artifact(OccupancyConfig(annotation=_ref(annotation), **settings), store, progress, force)


def estimate_alpha(store: StoreLike, *, annotation: Input, protocol: str = "measured", seed: int = 0,
                   progress: Progress | None = None, force: bool = False, **settings: Any) -> AlphaEstimate:
    """Estimate α: the pair count where the annotation records its pairs, else Algorithm 1 on Γ± alone.

    ``protocol`` names a setting (``measured`` or ``paper``, see
    :data:`vpil_data.stages.estimate_alpha.PROTOCOLS`); ``settings`` are fields of
    :class:`EstimateAlphaConfig` or of its classifier config, set over the protocol's values.
    """
    config = estimate_alpha_config(protocol, _ref(annotation), seed=seed, **settings)
    return _artifact(config, store, progress, force)


def train(store: StoreLike, *, annotation: Input, progress: Progress | None = None, force: bool = False,
          resume: bool = False, **settings: Any) -> Policy:
    """Learn a policy from an annotation: COMPILER, COMPILER-E or a baseline (settings: :class:`TrainConfig`).

    ``compiler-e`` without ``alpha_estimate`` estimates α first with ``alpha_protocol`` (an
    ``alpha-estimate`` artifact of its own, reused when it exists); ``resume`` continues this
    config's killed run from its last checkpoint.
    """
    if isinstance(settings.get("alpha_estimate"), Artifact):
        settings["alpha_estimate"] = settings["alpha_estimate"].ref
    return _artifact(TrainConfig(annotation=_ref(annotation), **settings), store, progress, force, resume=resume)


def evaluate(store: StoreLike, policy: Input, episodes: int = _evaluate.EPISODES, seed: int | None = None,
             deterministic: bool = True, mcap: str | os.PathLike | None = None,
             mcap_scene: McapScene | None = None) -> _evaluate.Evaluation:
    """Re-run a policy's evaluation on ``episodes`` seeds (default: the training run's own stream),
    optionally logged to a new MCAP file, with the body poses and frames ``mcap_scene`` asks for."""
    ref = _ref(policy) if isinstance(policy, str) else f"policy/{policy.ref}"
    return _evaluate.run(ref, _store(store), episodes, seed, deterministic, Path(mcap) if mcap is not None else None,
                         mcap_scene)


export_pairs = _annotate.export_pairs


def export(store: StoreLike, pool: Input, format_name: str, directory: str | os.PathLike,
           mcap_scene: McapScene | None = None) -> Path:
    """Write a pool outside the store as a Minari dataset (``minari``) or an MCAP log (``mcap``),
    the latter with the body poses and frames ``mcap_scene`` asks for."""
    chosen = Pool.resolve(_store(store), pool) if isinstance(pool, str) else Pool.of(pool)
    return _export.export(chosen, format_name, Path(directory), mcap_scene)
