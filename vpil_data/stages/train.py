"""Stage 5: learn a policy from an annotation — COMPILER, COMPILER-E and the baselines.

Each method is a record of :mod:`vpil_data.imitation.registry`; this stage resolves the
inputs the record asks for (α or α̂, the run it starts from), plans each seed's artifact,
calls :func:`vpil_data.imitation.loop.train` and writes the artifacts. Returns are
normalised so that a uniform random policy is 0 and the pool's expert-tier policy, on the
same evaluation seeds in the same action mode, is 1 (docs/benchmarks.md: why a learner can
sit above 1 on Hopper). A run checkpoints to ``<store>/.runs/<fingerprint>/checkpoint.pt``
every ``checkpoint_every`` steps; ``resume=True`` continues from there (running episodes
restart; the step count, optimiser, normalisers and random streams carry on).
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vpil_data.artifacts.hashing import strict_json
from vpil_data.artifacts.store import Draft, Store
from vpil_data.envs.spec import environment_versions
from vpil_data.errors import InputError
from vpil_data.formats.tables import write_table
from vpil_data.imitation import loop, registry
from vpil_data.imitation.loop import (CHECKPOINT_FORMAT, Interrupted, Trained, checkpoint_path, load_checkpoint,
                                      reference_returns, save_checkpoint)
from vpil_data.imitation.method import ESTIMATED, GIVEN, Batch, Method, MethodData
from vpil_data.imitation.objectives import Objective
from vpil_data.kinds import AlphaEstimate, Annotation, Policy, Reference
from vpil_data.kinds.policy import (CURVE_FILE, CURVE_PLOT, EVALUATION_FILE, POLICY_FILE, REWARD_FILE, TRAINING_EPISODES_FILE,
                                    evaluation_seeds)
from vpil_data.report import plots
from vpil_data.stages.base import Diverged, Progress, StageResult, check_seeds, config_dict, holding, no_progress
from vpil_data.imitation.train_config import OPTIONAL_SETTINGS, TrainConfig

__all__ = ["TrainConfig", "run", "run_seeds", "resolve_alpha", "resolve_starts_from"]


def resolve_alpha(config: TrainConfig, method: Method, annotation: Annotation, store: Store
                  ) -> tuple[float | None, AlphaEstimate | None]:
    """α and the alpha-estimate artifact it came from (if any), as the method's record asks."""
    if method.alpha == GIVEN:
        alpha = config.alpha if config.alpha is not None else annotation.alpha
        if alpha is None:
            raise InputError(f"annotation {annotation.ref} was not simulated with an α: give --alpha")
        return float(alpha), None
    if method.alpha != ESTIMATED:
        return None, None
    if config.alpha_estimate is None:
        raise InputError(f"{method.name} needs an alpha-estimate of the annotation: give --alpha-estimate, or train "
                         "through vpil train / vpil_data.api.train, which estimates α first")
    estimated = AlphaEstimate.resolve(store, config.alpha_estimate)
    if method.estimators and estimated.estimator not in method.estimators:
        raise InputError(f"{method.name} needs an alpha-estimate made by {' or '.join(method.estimators)}; "
                         f"{estimated.ref} was made by {estimated.estimator}")
    estimated.check_made_from(annotation)
    if estimated.is_guess and not config.accept_flagged_alpha:
        raise InputError(f"{method.name} will not train on alpha-estimate {estimated.ref}: α̂ = {estimated.alpha:.3f} is "
                         f"a guess ({'; '.join(estimated.flags) or 'clipped'}); give the estimator more to go on, or "
                         "pass --accept-flagged-alpha to train on it all the same")
    return estimated.alpha, estimated


def resolve_starts_from(config: TrainConfig, method: Method, annotation: Annotation, store: Store) -> Policy | None:
    """The policy of the method the record starts from (SSRR: AIRL), of the same annotation; None if none."""
    if method.starts_from is None:
        return None
    if config.initial_reward is None:
        raise InputError(f"{method.name} needs a {method.starts_from} policy of the annotation: give --initial-reward, "
                         f"or train through vpil train / vpil_data.api.train, which trains {method.starts_from} first")
    initial = Policy.resolve(store, config.initial_reward)
    if initial.config.get("method") != method.starts_from:
        raise InputError(f"policy {initial.ref} was not trained by {method.starts_from}: {method.name} starts from a "
                         f"{method.starts_from} policy of annotation {annotation.ref}")
    initial.check_made_from(annotation)
    return initial


# -- the stage -------------------------------------------------------------------------------------


@dataclass
class _Run:
    """One seed's run of a batch: its config, identity in the store and checkpoint."""

    config: TrainConfig
    name: str
    plain: dict[str, Any]
    inputs: list
    objective: Objective | None
    alpha: float | None
    estimate: AlphaEstimate | None
    initial: Policy | None  # the run of the method it starts from (SSRR: AIRL)
    fingerprint: str
    checkpoint: Path
    env_id: str


def run(config: TrainConfig, store: Store, progress: Progress = no_progress, force: bool = False,
        resume: bool = False, resume_from: Path | None = None) -> StageResult:
    """Train a policy; write a ``policy`` artifact with its learning curve and final evaluation."""
    result, = run_seeds([config], store, progress, force, resume, resume_from)
    if isinstance(result, Diverged):
        raise result
    return result


def run_seeds(configs: list[TrainConfig], store: Store, progress: Progress = no_progress, force: bool = False,
              resume: bool = False, resume_from: Path | None = None, continue_saved: bool = False
              ) -> list[StageResult | Diverged]:
    """Train one policy per config, the configs differing in their seed only; return each
    seed's result, or its :class:`Diverged` error.

    The methods that take env steps train all seeds at once in one process (stacked networks,
    one set of env workers). Each seed's artifact has the config, and so the fingerprint, of a
    solo run of that seed and the same contents (a seed's results do not depend on the seeds
    beside it); its metrics record the batch it was trained in. Seeds whose artifact exists
    are reused, not retrained.

    ``continue_saved``: a seed with a checkpoint of its config (a run that was stopped)
    continues from it, the others start afresh (what a sweep run again does); ``resume``
    requires every seed to have one.
    """
    check_seeds([c.seed for c in configs])
    for config in configs:
        config.validate()
    if len({dataclasses.replace(c, seed=0, alpha_estimate=None, initial_reward=None) for c in configs}) > 1:
        raise InputError("seeds trained together must share every setting but the seed")
    if resume_from is not None and len(configs) > 1:
        raise InputError("--resume-from names one seed's checkpoint; use --resume for several seeds")
    runs = [_plan(config, store) for config in configs]
    try:
        with holding(store, Policy, [(r.name, r.fingerprint) for r in runs],
                     force or resume or resume_from is not None) as existing:
            results: dict[int, StageResult | Diverged] = dict(existing)
            todo = [i for i in range(len(runs)) if i not in results]
            # a method whose data differ per seed, and target_kl (which ends each seed's epochs at
            # its own point), train their seeds one after another
            apart = registry.get(configs[0].method).trains_alone or configs[0].adversarial.ppo.target_kl is not None
            saved = {i: load_checkpoint(resume_from or runs[i].checkpoint, runs[i].fingerprint, runs[i].plain)
                     for i in todo if resume or resume_from or (continue_saved and runs[i].checkpoint.is_file())}
            for group in loop.lockstep_groups(todo, saved, apart):
                states = [saved[i] for i in group] if group[0] in saved else None
                results.update(zip(group, _train_and_write([runs[i] for i in group], states, store, progress)))
    except KeyboardInterrupt:
        saved = [r.checkpoint for r in runs if r.checkpoint.is_file()]
        raise Interrupted(saved[0] if saved else None) from None
    return [results[i] for i in range(len(runs))]


def _plan(config: TrainConfig, store: Store) -> _Run:
    method = registry.get(config.method)
    annotation = Annotation.resolve(store, config.annotation)
    spec = annotation.pool().env
    if config.env_id is not None and config.env_id != spec.env_id:
        raise InputError(f"annotation {annotation.ref} is of {spec.env_id}, not of --env {config.env_id}")
    alpha, estimate = resolve_alpha(config, method, annotation, store)
    initial = resolve_starts_from(config, method, annotation, store)
    inputs = [annotation] + ([estimate] if estimate else []) + ([initial] if initial else [])
    name = config.name or annotation.child_name(f"-{config.method}")
    unused = set(OPTIONAL_SETTINGS) - set(method.settings)
    # AIRL's log_probability came later: at its default, its runs keep their fingerprints
    plain = {k: v for k, v in config_dict(config, left_out_when_default=("airl.log_probability",)).items()
             if k not in unused and k != "accept_flagged_alpha"} | {  # a permission, not a setting
        "annotation": annotation.ref, "name": name, "alpha_used": alpha, "alpha_estimate": estimate.ref if estimate else None}
    if initial is not None:
        plain["initial_reward"] = initial.ref
    fingerprint = Store.fingerprint(Policy.KIND, plain, inputs)
    return _Run(config, name, plain, inputs, method.make_objective(config.objective, alpha), alpha, estimate, initial,
                fingerprint, checkpoint_path(store.root, fingerprint), spec.env_id)


def _train_and_write(runs: list[_Run], states: list[dict] | None, store: Store, progress: Progress
                     ) -> list[StageResult | Diverged]:
    """Train the seeds of ``runs`` (together) and write each one's artifact."""
    config, method = runs[0].config, registry.get(runs[0].config.method)
    annotation = runs[0].inputs[0]
    pool = annotation.pool()
    spec = pool.env
    seeds = [evaluation_seeds(r.config.seed, config.eval_episodes) for r in runs]
    start = time.perf_counter()
    # Each evaluation is a block of min(8, episodes) envs, as a solo run has always used (sampled
    # actions draw their noise per vector step); the seeds' blocks step together on every core.
    references = reference_returns(pool, spec, spec.describe(), seeds)
    batch = Batch([r.config for r in runs], spec.describe(), spec, MethodData(annotation, method.reads, method.name),
                  [r.objective for r in runs] if runs[0].objective else None, progress, states=states,
                  starts_from=[r.initial for r in runs] if runs[0].initial else None)

    def save(k: int, state: dict) -> None:
        save_checkpoint(runs[k].checkpoint, {"format": CHECKPOINT_FORMAT, "fingerprint": runs[k].fingerprint,
                                             "config": runs[k].plain, **state})

    trained = [Diverged(r.config.seed, t.diverged) if t.diverged is not None else t
               for r, t in zip(runs, loop.train(method, batch, seeds, references, save))]
    results: list[StageResult | Diverged] = []
    for planned, outcome, eval_seeds, reference in zip(runs, trained, seeds, references):
        if isinstance(outcome, Diverged):
            results.append(outcome)
            continue
        execution = {"seeds_together": [r.config.seed for r in runs]} if len(runs) > 1 else {}

        def write(draft: Draft, planned=planned, outcome=outcome, eval_seeds=eval_seeds, reference=reference,
                  execution=execution) -> None:
            _write_policy(draft, planned, outcome, eval_seeds, reference, execution, time.perf_counter() - start)

        artifact = store.create(Policy.KIND, planned.name, planned.plain, planned.inputs, write, environment_versions())
        loop.discard_checkpoint(planned.checkpoint)  # the artifact holds the result now
        results.append(StageResult(Policy.of(artifact), reused=False))
    return results


def _write_policy(draft: Draft, planned: _Run, trained: Trained, seeds: list[int], reference: Reference,
                  execution: dict[str, Any], wall_time_s: float) -> None:
    config, curve, episodes = planned.config, trained.curve, trained.episodes
    stochastic_mean, stochastic_std = trained.final_stochastic
    trained.policy.save(draft.path / POLICY_FILE)
    if trained.reward is not None:
        torch.save(trained.reward, draft.path / REWARD_FILE)
    write_table(draft.path / CURVE_FILE, "learning-curve", {k: [row[k] for row in curve] for k in curve[0]})
    write_table(draft.path / TRAINING_EPISODES_FILE, "training-episodes", {
        "step": [e[0] for e in episodes], "return": [e[1] for e in episodes], "length": [e[2] for e in episodes]})
    plots.learning_curve(draft.path / CURVE_PLOT, curve, f"{config.method} on {planned.env_id}")
    last100 = [e[1] for e in episodes[-100:]]
    final = curve[-1]
    draft.metrics.update({
        "method": config.method, "objective": planned.objective.name if planned.objective else None,
        "alpha": planned.alpha, **(planned.estimate.provenance if planned.estimate else {}),
        "final_return_mean": final["eval_return_mean"], "final_return_std": final["eval_return_std"],
        "final_normalised_return": final["eval_normalised_return"],
        "final_stochastic_return_mean": stochastic_mean, "final_stochastic_return_std": stochastic_std,
        "final_stochastic_normalised_return": reference.normalise(stochastic_mean, False),
        "train_return_last100": float(np.mean(last100)) if last100 else None,
        "train_normalised_last100": reference.normalise(float(np.mean(last100)), False) if last100 else None,
        "random_return": reference.random_return, "expert_return_deterministic": reference.expert_deterministic,
        "expert_return_stochastic": reference.expert_stochastic,
        "env_steps": trained.env_steps, "wall_time_s": round(trained.wall_time_s + wall_time_s, 1),
        **trained.extra, **execution,
    })
    (draft.path / EVALUATION_FILE).write_text(json.dumps(strict_json(
        {"seeds": seeds, "reference": reference.__dict__, "final": final,
         "final_stochastic": {"return_mean": stochastic_mean, "return_std": stochastic_std}}),
        indent=1, sort_keys=True, allow_nan=False) + "\n")


