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
import os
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
from vpil_data.rl.ppo import MAX_ENVS
from vpil_data.stages.base import Diverged, Progress, StageResult, check_seeds, config_dict, holding, no_progress
from vpil_data.imitation.train_config import OPTIONAL_SETTINGS, TrainConfig

__all__ = ["TrainConfig", "run", "run_seeds", "train_together", "resolve_alpha", "resolve_starts_from"]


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
    if len({dataclasses.replace(c, seed=0, alpha_estimate=None, initial_reward=None) for c in configs}) > 1:
        raise InputError("seeds trained together must share every setting but the seed")
    if resume_from is not None and len(configs) > 1:
        raise InputError("--resume-from names one seed's checkpoint; use --resume for several seeds")
    return train_together(configs, store, progress, force, resume, resume_from, continue_saved)


def train_together(configs: list[TrainConfig], store: Store, progress: Progress = no_progress, force: bool = False,
                   resume: bool = False, resume_from: Path | None = None, continue_saved: bool = False,
                   max_members: int | None = None) -> list[StageResult | Diverged]:
    """Train one policy per config in as few processes' worth of learners as they allow: the
    configs of one env and one learner (PPO settings, budget, evaluation and checkpoint
    cadence) train as one *row*, every method, annotation, α and seed a member of one
    stacked PPO learner with one set of env workers, each with its own data, objective,
    discriminator and seed. Return each config's result, or its :class:`Diverged` error.

    Each artifact has the config, fingerprint and contents of the config's solo run (what a
    member computes does not depend on the members beside it); its metrics record how many
    members it was trained with. Members already in the store are reused, not retrained;
    rows larger than ``max_members`` (default: :func:`row_capacity`) are split. ``resume``
    and ``continue_saved`` as :func:`run_seeds`, member by member.
    """
    if not configs:
        raise InputError("give at least one train config")
    for config in configs:
        config.validate()
    runs = [_plan(config, store) for config in configs]
    fingerprints = [r.fingerprint for r in runs]
    twice = next((i for i, f in enumerate(fingerprints) if fingerprints.index(f) != i), None)
    if twice is not None:
        raise InputError(f"{runs[twice].name} (seed {runs[twice].config.seed}) is asked for twice: the same config "
                         "and inputs make one artifact")
    try:
        with holding(store, Policy, [(r.name, r.fingerprint) for r in runs],
                     force or resume or resume_from is not None) as existing:
            results: dict[int, StageResult | Diverged] = dict(existing)
            todo = [i for i in range(len(runs)) if i not in results]
            saved = {i: load_checkpoint(resume_from or runs[i].checkpoint, runs[i].fingerprint, runs[i].plain)
                     for i in todo if resume or resume_from or (continue_saved and runs[i].checkpoint.is_file())}
            for row in plan_rows(runs, todo, saved, max_members):
                parts = [[runs[i] for i in part] for part in row]
                states = [saved[i] for part in row for i in part] if row[0][0] in saved else None
                results.update(zip([i for part in row for i in part], _train_and_write(parts, states, store, progress)))
    except KeyboardInterrupt:
        saved = [r.checkpoint for r in runs if r.checkpoint.is_file()]
        raise Interrupted(saved[0] if saved else None) from None
    return [results[i] for i in range(len(runs))]


ROW_MEMBER_MEMORY_MB = 90
"""Resident memory one member of a row adds (networks, optimiser moments, rollout buffers, its
envs in the workers), rounded up from the larger of the two measured, 43 MB on Hopper and
88 MB on HalfCheetah: docs/benchmarks.md, "A sweep row in one process"."""
MAX_ROW_MEMBERS = 128
"""Members one row trains at most, whatever the memory (each steps ``n_envs`` envs; the
learner's envs are bounded by :data:`~vpil_data.rl.ppo.MAX_ENVS`)."""


def row_capacity(n_envs: int, available_mb: float | None = None) -> int:
    """Members one row may hold: half of the memory available now, at
    :data:`ROW_MEMBER_MEMORY_MB` each, within :data:`MAX_ROW_MEMBERS` and the learner's envs."""
    if available_mb is None:
        available_mb = available_memory_mb()
    by_memory = int(0.5 * available_mb // ROW_MEMBER_MEMORY_MB)
    return max(1, min(MAX_ROW_MEMBERS, MAX_ENVS // n_envs, by_memory))


def available_memory_mb() -> float:
    """MemAvailable of /proc/meminfo (Linux); elsewhere, physical memory."""
    try:
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**20


def plan_rows(runs: list[_Run], todo: list[int], saved: dict[int, dict], max_members: int | None = None
              ) -> list[list[list[int]]]:
    """The rows that the members ``todo`` train in, each a list of parts (member indices that
    share one reward source: one method on one annotation, every setting but seed and α alike).

    Members share a row when they share the env, the PPO settings, the budget, the evaluation
    and checkpoint cadence and the step their checkpoint is at (rows step in lockstep). A
    method learned offline trains its part alone; a method whose data differ per seed
    (``trains_alone``: GAIL_expert) has a part per member; ``target_kl``, which ends each
    member's epochs at its own point, trains each member alone.
    """
    rows: dict[Any, dict[Any, list[int]]] = {}
    for i in todo:
        run = runs[i]
        config, method = run.config, registry.get(run.config.method)
        step = saved[i]["trainer"]["learner"]["steps"] if i in saved else -1
        shared = dataclasses.replace(config, seed=0, alpha=None, alpha_estimate=None, initial_reward=None, name=None)
        part = (i,) if method.trains_alone or config.adversarial.ppo.target_kl is not None else \
            (config.method, run.inputs[0].ref, shared)
        if not method.takes_env_steps:
            row = ("offline", part, step)
        elif config.adversarial.ppo.target_kl is not None:
            row = ("alone", i)
        else:
            row = (run.inputs[0].pool().env, config.adversarial.ppo, config.steps, config.eval_every, config.eval_episodes,
                   config.checkpoint_every, step)
        rows.setdefault(row, {}).setdefault(part, []).append(i)
    planned = []
    for parts in rows.values():
        members = [i for part in parts.values() for i in part]
        capacity = max_members or row_capacity(runs[members[0]].config.adversarial.ppo.n_envs)
        row: list[list[int]] = []
        for part in parts.values():
            while part:
                room = capacity - sum(map(len, row))
                row.append(part[:room])
                part = part[room:]
                if sum(map(len, row)) == capacity:
                    planned.append(row)
                    row = []
        if row:
            planned.append(row)
    return planned


def check(config: TrainConfig, store: Store) -> None:
    """A one-line error where ``config`` cannot train (its inputs, α, the run it starts from), before any work."""
    config.validate()
    _plan(config, store)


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


def _train_and_write(parts: list[list[_Run]], states: list[dict] | None, store: Store, progress: Progress
                     ) -> list[StageResult | Diverged]:
    """Train the members of ``parts`` (together: one row) and write each one's artifact."""
    runs = [r for part in parts for r in part]
    start = time.perf_counter()
    seeds = [evaluation_seeds(r.config.seed, r.config.eval_episodes) for r in runs]
    # Each evaluation is a block of min(8, episodes) envs, as a solo run has always used (sampled
    # actions draw their noise per vector step); the members' blocks step together on every core.
    references = _references(runs, seeds)
    groups, first = [], 0
    for part in parts:
        method, annotation = registry.get(part[0].config.method), part[0].inputs[0]
        spec = annotation.pool().env
        mine = states[first:first + len(part)] if states is not None else None
        groups.append((method, Batch([r.config for r in part], spec.describe(), spec,
                                     MethodData(annotation, method.reads, method.name),
                                     [r.objective for r in part] if part[0].objective else None, progress, states=mine,
                                     starts_from=[r.initial for r in part] if part[0].initial else None)))
        first += len(part)

    def save(k: int, state: dict) -> None:
        save_checkpoint(runs[k].checkpoint, {"format": CHECKPOINT_FORMAT, "fingerprint": runs[k].fingerprint,
                                             "config": runs[k].plain, **state})

    trained = [Diverged(r.config.seed, t.diverged) if t.diverged is not None else t
               for r, t in zip(runs, loop.train(groups, seeds, references, save))]
    together = ({"members_together": len(runs)} if len(runs) > 1 else {}) | (
        {"seeds_together": [r.config.seed for r in runs]} if len(parts) == 1 and len(runs) > 1 else {})
    results: list[StageResult | Diverged] = []
    for planned, outcome, eval_seeds, reference in zip(runs, trained, seeds, references):
        if isinstance(outcome, Diverged):
            results.append(outcome)
            continue

        def write(draft: Draft, planned=planned, outcome=outcome, eval_seeds=eval_seeds, reference=reference) -> None:
            _write_policy(draft, planned, outcome, eval_seeds, reference, together, time.perf_counter() - start)

        artifact = store.create(Policy.KIND, planned.name, planned.plain, planned.inputs, write, environment_versions())
        loop.discard_checkpoint(planned.checkpoint)  # the artifact holds the result now
        results.append(StageResult(Policy.of(artifact), reused=False))
    return results


def _references(runs: list[_Run], seeds: list[list[int]]) -> list[Reference]:
    """Each member's reference returns: members of one pool with the same evaluation seeds share one."""
    keys = [(r.inputs[0].pool().ref, tuple(s)) for r, s in zip(runs, seeds)]
    distinct = list(dict.fromkeys(keys))
    by_pool: dict[str, list[tuple[int, ...]]] = {}
    for pool_ref, member_seeds in distinct:
        by_pool.setdefault(pool_ref, []).append(member_seeds)
    measured = {}
    for run in runs:
        pool = run.inputs[0].pool()
        if pool.ref in by_pool:
            spec = pool.env
            wanted = by_pool.pop(pool.ref)
            measured.update(zip([(pool.ref, s) for s in wanted],
                                reference_returns(pool, spec, spec.describe(), [list(s) for s in wanted])))
    return [measured[key] for key in keys]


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


