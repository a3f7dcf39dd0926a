"""Stage 5: learn a policy from an annotation — COMPILER, COMPILER-E and the baselines.

Methods:

- ``compiler``: α given (default: the α the annotation was simulated with); eq. 8.
- ``compiler-e``: α from an ``alpha-estimate`` artifact of the same annotation (the
  public API's :func:`vpil_data.api.train`, which the CLI calls, makes one first with
  ``estimate-alpha``'s protocol ``alpha_protocol`` when none is given); the policy records
  which protocol made α̂ and its interval.
- ``compiler-e-km``: the same with α̂ from the kernel-mean estimator (KM1) in place of
  BBE: the paper's second COMPILER-E row.
- ``gail``: GAIL with Γ+ as the demonstrations (the paper's main baseline).
- ``gail-expert``: GAIL on expert-level demonstrations (the skyline, the paper's
  GAIL_expert): as many episodes of the pool's expert tier as Γ+ has trajectories, drawn
  by the seed; the one method that reads which episodes are expert.
- ``airl``: AIRL (Fu, Luo & Levine 2018) on Γ+: the disentangled discriminator
  exp f / (exp f + π) with f = g + γh(s') − h(s), reward f − log π
  (:mod:`vpil_data.imitation.airl`).
- ``cail``: CAIL (Zhang et al. 2021) on Γ+ and Γ− together, with 5 % of their trajectories
  labelled with their true quality (the episode's return), drawn by the seed: the one
  method besides ``gail-expert`` that reads ground truth, and only that
  (:mod:`vpil_data.imitation.cail`).
- ``bc``: behaviour cloning on Γ+.
- ``trex``: T-REX (Brown et al. 2019) as the paper sets it: a reward learned from every Γ+
  trajectory ranked above every Γ− one (:mod:`vpil_data.imitation.preferences`), then PPO
  on it.
- ``drex``: D-REX (Brown, Goo & Niekum 2019): behaviour cloning on Γ+, rollouts of the clone
  at a schedule of ε-greedy noise ranked by their noise
  (:mod:`vpil_data.imitation.noise_ranking`), T-REX on those rankings, PPO on the result.
- ``ssrr``: SSRR (Chen, Paleja & Gombolay 2020): from an ``airl`` policy of the same
  annotation (``initial_reward``; :func:`vpil_data.api.train` trains one first with the same
  budget when none is given), noise-injected rollouts of its policy scored by its reward,
  a sigmoid fitted to score against noise, a reward regressed onto the curve, PPO on it
  (:mod:`vpil_data.imitation.ssrr`).

``objective="reference"`` swaps eq. 8 for the reference code's coded loss (compiler
methods only). Evaluation: the deterministic policy every ``eval_every`` env steps on
``eval_episodes`` fixed seeds drawn apart from the training seeds, the final policy also
with sampled actions, plus the paper's metric (the mean env return of the last 100
training episodes, whose actions are sampled). Every return is normalised against a
reference measured the same way: a uniform random policy is 0, and the pool's expert-tier
policy, run on the same evaluation seeds with the same action mode (mean action for the
deterministic evaluation, sampled actions for the stochastic one and for the training
episodes), is 1. A learner that imitates the expert well sits near 1; above 1 it is
steadier (or, with sampled actions, less noisy) than the expert policy on those seeds,
which docs/benchmarks.md measures on Hopper.

The discriminator draws each source's samples, the policy's included, per trajectory for
COMPILER and COMPILER-E (every trajectory weighs the same: the occupancy Theorem 2 counts)
and per transition for GAIL (``adversarial.discriminator.sampling`` overrides either; see
:mod:`vpil_data.imitation.sampling`).

A run checkpoints to ``<store>/.runs/<fingerprint>/checkpoint.pt`` every
``checkpoint_every`` steps; ``resume=True`` continues from there. Episodes that were
running when the run stopped restart on resume (an env's physics state is not saved);
the step count, optimiser, normalisers and random streams carry on.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vpil_data.artifacts.hashing import strict_json
from vpil_data.artifacts.store import Draft, Store
from vpil_data.envs.spec import EnvInfo, EnvSpec, environment_versions
from vpil_data.errors import InputError
from vpil_data.formats.records import read_record
from vpil_data.formats.tables import write_table
from vpil_data.imitation import objectives
from vpil_data.imitation.adversarial import AdversarialConfig, AdversarialTrainer
from vpil_data.imitation.airl import (AIRLConfig, AIRLDiscriminator, demonstration_rows, episode_return, load_reward,
                                     reward_record)
from vpil_data.imitation.bc import BCConfig, train_bc
from vpil_data.imitation.cail import CAILConfig
from vpil_data.imitation.noise_ranking import NoiseRankingConfig, noisy_rollouts, ranked_by_noise
from vpil_data.imitation.ssrr import fit_sigmoid
from vpil_data.imitation.preferences import LearnedReward, PreferenceConfig, Ranked, RewardEnsemble, split_rows
from vpil_data.kinds import EXPERT, AlphaEstimate, Annotation, Policy, Pool, Reference, Transitions
from vpil_data.nn import threads
from vpil_data.kinds.policy import (CURVE_FILE, CURVE_PLOT, EVALUATION_FILE, POLICY_FILE, REWARD_FILE, TRAINING_EPISODES_FILE,
                                    evaluation_seeds)
from vpil_data.report import plots
from vpil_data.rl.rollout import Block, evaluate, evaluate_blocks
from vpil_data.rl.vec_env import VecEnv
from vpil_data.stages.base import Diverged, Progress, StageResult, config_dict, holding, no_progress

METHODS = ("compiler", "compiler-e", "compiler-e-km", "gail", "gail-expert", "airl", "cail", "bc", "trex", "drex",
           "ssrr")
ESTIMATED = {"compiler-e": None, "compiler-e-km": "km1"}
"""The methods that train on α̂, each with the estimator that makes it (None: the protocol's own)."""
LEARNED_REWARD = ("trex", "drex", "ssrr")
SETTINGS_USED = {"preference": LEARNED_REWARD, "noise_ranking": ("drex", "ssrr"), "airl": ("airl", "ssrr", "cail"),
                 "initial_reward": ("ssrr",), "cail": ("cail",)}
"""Settings that only some methods read; the others' fingerprints leave them out (so a new
method's settings never change an existing artifact's identity)."""
OBJECTIVES = ("paper", "reference")
CHECKPOINT_FORMAT = "vpil-train-checkpoint/1"


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``vpil train``.

    Attributes:
        annotation: annotation ref: the Γ+ and Γ− to learn from.
        method: ``compiler`` (α known), ``compiler-e`` (α estimated by BBE),
            ``compiler-e-km`` (by KM1), ``gail`` (Γ+ as the demonstrations), ``gail-expert``
            (the skyline, the paper's GAIL_expert: as many of the pool's expert-tier episodes
            as Γ+ has trajectories, the one method that reads which are expert), ``airl``
            (AIRL on Γ+), ``cail`` (confidence-weighted AIRL on Γ± with 5 % labels), ``bc``
            (behaviour cloning on Γ+), ``trex`` (Γ+ ranked above Γ−), ``drex`` (rollouts
            of a clone ranked by injected noise) or ``ssrr`` (a reward regressed onto the
            noise–performance curve of an AIRL run).
        env_id: when given, must be the annotation's env (a guard against mix-ups).
        alpha: α for ``compiler`` (default: the annotation's configured α).
        alpha_estimate: ref of an ``alpha-estimate`` of the annotation, for ``compiler-e``
            (``compiler-e-km``: one made with a kernel-mean estimator).
        alpha_protocol: the ``estimate-alpha`` protocol (``measured`` or ``paper``) that
            :func:`vpil_data.api.train` estimates α with when ``alpha_estimate`` is not
            given; ignored with ``alpha_estimate``.
        objective: ``paper`` (eq. 8) or ``reference`` (the authors' coded loss).
        steps: env-step budget (not used by ``bc``, which takes no env steps).
        eval_every: env steps between deterministic evaluations.
        eval_episodes: episodes per deterministic evaluation (on fixed seeds apart from training's).
        checkpoint_every: env steps between resumable checkpoints.
        adversarial: the PPO learner and discriminator of the adversarial methods (the PPO
            learner alone for ``trex`` and ``drex``).
        bc: behaviour cloning settings (``bc``, and ``drex``'s clone).
        preference: T-REX reward learning (``trex``, ``drex``).
        noise_ranking: D-REX's noise schedule (``drex``).
        airl: AIRL's own settings (``airl``, and the AIRL run ``ssrr`` starts from).
        initial_reward: ref of the ``airl`` policy of this annotation that ``ssrr`` starts from.
        cail: CAIL's labels and confidence step (``cail``).
        seed: seeds the learner, the discriminator and the evaluation seeds.
        name: the artifact's name (default: the annotation's name ending in ``-<method>``).
    """

    annotation: str
    method: str = field(default="compiler-e", metadata={"choices": METHODS})
    env_id: str | None = None
    alpha: float | None = None
    alpha_estimate: str | None = None
    alpha_protocol: str = "measured"
    objective: str = field(default="paper", metadata={"choices": OBJECTIVES})
    steps: int = 1_000_000
    eval_every: int = 50_000
    eval_episodes: int = 10
    checkpoint_every: int = 100_000
    adversarial: AdversarialConfig = field(default_factory=AdversarialConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    preference: PreferenceConfig = field(default_factory=PreferenceConfig)
    noise_ranking: NoiseRankingConfig = field(default_factory=NoiseRankingConfig)
    airl: AIRLConfig = field(default_factory=AIRLConfig)
    initial_reward: str | None = None
    cail: CAILConfig = field(default_factory=CAILConfig)
    seed: int = 0
    name: str | None = None

    def validate(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"unknown method {self.method!r}: choose from {', '.join(METHODS)}")
        if self.objective not in OBJECTIVES:
            raise InputError(f"unknown objective {self.objective!r}: choose from {', '.join(OBJECTIVES)}")
        if self.objective == "reference" and not self.method.startswith("compiler"):
            raise InputError("--objective reference applies to compiler and compiler-e only")
        if self.alpha is not None and self.method != "compiler":
            raise InputError("--alpha applies to --method compiler only (compiler-e estimates it)")
        if self.alpha is not None and not 0 < self.alpha <= 1:
            raise InputError(f"--alpha must be in (0, 1], got {self.alpha}")
        if self.method in LEARNED_REWARD and self.adversarial.reward is not None:
            raise InputError(f"--reward applies to the discriminator's reward; {self.method} trains on its learned one")
        if self.initial_reward is not None and self.method != "ssrr":
            raise InputError("--initial-reward applies to --method ssrr only")
        if self.alpha_estimate is not None and self.method not in ESTIMATED:
            raise InputError(f"--alpha-estimate applies to --method {' or '.join(ESTIMATED)} only")
        if min(self.steps, self.eval_every, self.eval_episodes, self.checkpoint_every) < 1:
            raise InputError("steps, eval-every, eval-episodes and checkpoint-every must be positive")
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        self.adversarial.validate()
        self.bc.validate()
        self.preference.validate()
        self.noise_ranking.validate()
        self.cail.validate()
        self.airl.validate()


# -- evaluation ------------------------------------------------------------------------------


class RandomPolicy:
    """Uniform random actions in the env's bounds: the 0 of the normalised return."""

    def __init__(self, info: EnvInfo) -> None:
        self.low, self.high = info.action_low, info.action_high

    def act(self, obs: np.ndarray, deterministic: bool = False, generator: torch.Generator | None = None) -> np.ndarray:
        u = torch.rand((len(obs), len(self.low)), generator=generator, dtype=torch.float64).numpy()
        return self.low + u * (self.high - self.low)


def reference_returns(pool: Pool, spec: EnvSpec, info: EnvInfo, seeds: list[list[int]]) -> list[Reference]:
    """For each run's evaluation seeds, the random policy's and the expert tier's mean returns,
    both modes; every run's episodes are stepped together, each exactly as it runs alone."""
    expert = pool.demonstrators().policy(EXPERT)
    blocks = [Block(policy, run_seeds, deterministic) for run_seeds in seeds
              for policy, deterministic in ((RandomPolicy(info), False), (expert, True), (expert, False))]
    means = [float(returns.mean()) for returns, _ in evaluate_blocks(blocks, spec)]
    return [Reference(*means[i:i + 3]) for i in range(0, len(means), 3)]


def evaluate_policies(policies: list, spec: EnvSpec, seeds: list[list[int]], deterministic: bool = True
                      ) -> list[tuple[float, float]]:
    """Mean and std of each policy's returns on its own evaluation seeds, all stepped together."""
    results = evaluate_blocks([Block(p, s, deterministic) for p, s in zip(policies, seeds)], spec)
    return [(float(returns.mean()), float(returns.std())) for returns, _ in results]


# -- data --------------------------------------------------------------------------------------


def expert_transitions(pool: Pool, count: int, seed: int) -> Transitions:
    """``count`` episodes of the pool's expert tier (all of them if it has fewer), drawn by
    ``seed``: the ``gail-expert`` skyline's demonstrations, ground truth that no other
    method reads."""
    ids = pool.expert_ids()
    if not ids:
        raise InputError(f"pool {pool.ref} has no expert tier for gail-expert")
    drawn = np.random.default_rng([seed, 0x5C1]).choice(ids, min(count, len(ids)), replace=False)
    return pool.transitions(sorted(drawn.tolist()))


def both_sides(gamma) -> Transitions:
    """Γ+ and Γ− as one set of demonstrations (CAIL's): Γ−'s trajectories numbered after Γ+'s."""
    plus, minus = gamma.plus, gamma.minus
    offset = len(gamma.plus_episodes)
    return Transitions(np.concatenate([plus.observations, minus.observations]),
                       np.concatenate([plus.actions, minus.actions]),
                       np.concatenate([plus.episode_ids, minus.episode_ids]), np.concatenate([plus.steps, minus.steps]),
                       np.concatenate([plus.trajectories, minus.trajectories + offset]))


def cail_labels(annotation: Annotation, fraction: float, seed: int) -> dict[int, float]:
    """CAIL's labels: ``fraction`` of the Γ+ and Γ− trajectories (at least two), drawn by
    ``seed``, each with its episode's true return. The only ground truth CAIL reads: the
    pool's table is consulted for the drawn episodes alone.

    Returns:
        trajectory number (Γ+'s first, then Γ−'s, as :func:`both_sides` numbers them) -> return.
    """
    plus, minus = annotation.gamma_episodes()
    episodes = plus + minus
    count = min(len(episodes), max(2, round(fraction * len(episodes))))
    drawn = sorted(np.random.default_rng([seed, 0xCA11]).choice(len(episodes), count, replace=False).tolist())
    returns = annotation.pool().episode_returns([episodes[t] for t in drawn])
    return {t: returns[episodes[t]] for t in drawn}


def resolve_alpha(config: TrainConfig, annotation: Annotation, store: Store) -> tuple[float | None, AlphaEstimate | None]:
    """α and the alpha-estimate artifact it came from (if any), per method."""
    if config.method == "compiler":
        alpha = config.alpha if config.alpha is not None else annotation.alpha
        if alpha is None:
            raise InputError(f"annotation {annotation.ref} was not simulated with an α: give --alpha")
        return float(alpha), None
    if config.method not in ESTIMATED:
        return None, None
    if config.alpha_estimate is None:
        raise InputError("compiler-e needs an alpha-estimate of the annotation: give --alpha-estimate, or train "
                         "through vpil train / vpil_data.api.train, which estimates α first")
    estimated = AlphaEstimate.resolve(store, config.alpha_estimate)
    wanted = ESTIMATED[config.method]
    if wanted is not None and estimated.config.get("estimator") not in ("km1", "km2"):
        raise InputError(f"{config.method} needs an alpha-estimate made by a kernel-mean estimator; "
                         f"{estimated.ref} was made by {estimated.config.get('estimator')}")
    made_from = estimated.annotation()
    if (made_from.name, made_from.version) != (annotation.name, annotation.version):
        raise InputError(f"alpha-estimate {estimated.ref} was made from annotation {made_from.ref}, "
                         f"not from {annotation.ref}")
    return estimated.alpha, estimated


def resolve_initial_reward(config: TrainConfig, annotation: Annotation, store: Store) -> Policy | None:
    """SSRR's starting point: an ``airl`` policy of the same annotation, or None for other methods."""
    if config.method != "ssrr":
        return None
    if config.initial_reward is None:
        raise InputError("ssrr needs an airl policy of the annotation: give --initial-reward, or train through "
                         "vpil train / vpil_data.api.train, which trains AIRL first")
    initial = Policy.resolve(store, config.initial_reward)
    made_from = initial.annotation()
    if initial.config.get("method") != "airl" or (made_from.name, made_from.version) != (annotation.name, annotation.version):
        raise InputError(f"policy {initial.ref} is not an airl policy of annotation {annotation.ref}")
    return initial


def _alpha_provenance(estimate: AlphaEstimate | None) -> dict[str, Any]:
    """Which estimate-alpha setting made COMPILER-E's α̂, its interval and its warnings."""
    if estimate is None:
        return {}
    return {"alpha_protocol": estimate.protocol, "alpha_interval": estimate.interval, "alpha_flags": estimate.flags}


def make_objective(method: str, objective: str, alpha: float | None) -> objectives.Objective:
    if method == "compiler" or method in ESTIMATED:
        return objectives.compiler(alpha) if objective == "paper" else objectives.compiler_reference(alpha)
    if method == "airl":
        return objectives.airl()
    if method == "cail":
        return objectives.cail()
    return objectives.gail(objectives.EXPERT if method == "gail-expert" else objectives.GAMMA_PLUS)


# -- checkpoints ---------------------------------------------------------------------------------


class Interrupted(KeyboardInterrupt):
    """A training run stopped by Ctrl-C or SIGTERM; ``checkpoint`` is the file ``resume``
    continues from, or None when the run stopped before its first checkpoint."""

    def __init__(self, checkpoint: Path | None) -> None:
        super().__init__()
        self.checkpoint = checkpoint


def checkpoint_path(store: Store, fingerprint: str) -> Path:
    return store.root / ".runs" / fingerprint[:24] / "checkpoint.pt"


def _save_checkpoint(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.partial")  # each writer its own, even two forced runs
    torch.save(payload, partial)
    os.replace(partial, path)  # a kill mid-write leaves the previous checkpoint whole


def load_checkpoint(path: Path, fingerprint: str, config: dict) -> dict:
    """A checkpoint of exactly this config, or a one-line error."""
    if not path.is_file():
        raise InputError(f"no checkpoint to resume at {path}")
    payload = read_record(path, CHECKPOINT_FORMAT, "training checkpoint")
    if payload["fingerprint"] != fingerprint:
        differ = sorted(k for k in set(config) | set(payload["config"]) if config.get(k) != payload["config"].get(k))
        raise InputError(f"{path} is a checkpoint of another config (differs in: {', '.join(differ) or 'inputs'})")
    return payload


# -- the stage -------------------------------------------------------------------------------------


@dataclass
class _Run:
    """One seed's run of a batch: its config, identity in the store and checkpoint."""

    config: TrainConfig
    name: str
    plain: dict[str, Any]
    inputs: list
    objective: objectives.Objective | None
    alpha: float | None
    estimate: AlphaEstimate | None
    initial: Policy | None  # ssrr's AIRL run
    fingerprint: str
    checkpoint: Path
    env_id: str


@dataclass
class _Trained:
    """What training left for a seed's artifact to record."""

    policy: Any
    curve: list[dict[str, Any]]
    episodes: list
    env_steps: int
    wall_time_s: float
    extra: dict[str, Any]
    reward: dict[str, Any] | None = None  # the learned reward an artifact keeps (AIRL's f), if any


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

    The adversarial methods train all seeds at once in one process (stacked networks, one
    set of env workers; :class:`~vpil_data.imitation.adversarial.AdversarialTrainer`). Each
    seed's artifact has the config, and so the fingerprint, of a solo run of that seed and
    the same contents (a seed's results do not depend on the seeds beside it); its metrics
    record the batch it was trained in. Seeds whose artifact exists are reused, not retrained.

    ``continue_saved``: a seed with a checkpoint of its config (a run that was stopped)
    continues from it, the others start afresh (what a sweep run again does); ``resume``
    requires every seed to have one.
    """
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
            # gail-expert draws its demonstrations with the seed, and target_kl ends each seed's
            # epochs at its own point: their seeds train one after another
            apart = configs[0].method == "gail-expert" or configs[0].adversarial.ppo.target_kl is not None
            saved = {i: load_checkpoint(resume_from or runs[i].checkpoint, runs[i].fingerprint, runs[i].plain)
                     for i in todo if resume or resume_from or (continue_saved and runs[i].checkpoint.is_file())}
            for group in _lockstep_groups(todo, saved, apart):
                states = [saved[i] for i in group] if group[0] in saved else None
                results.update(zip(group, _train_and_write([runs[i] for i in group], states, store, progress)))
    except KeyboardInterrupt:
        saved = [r.checkpoint for r in runs if r.checkpoint.is_file()]
        raise Interrupted(saved[0] if saved else None) from None
    return [results[i] for i in range(len(runs))]


def _lockstep_groups(todo: list[int], saved: dict[int, dict], apart: bool) -> list[list[int]]:
    """The batches that ``todo`` trains in: seeds step together, so a batch is the fresh seeds
    or the seeds saved at one step (each seed alone when ``apart``)."""
    if apart:
        return [[i] for i in todo]
    batches: dict[int, list[int]] = {}
    for i in todo:
        step = saved[i]["trainer"]["learner"]["steps"] if i in saved else -1
        batches.setdefault(step, []).append(i)
    return list(batches.values())


def _plan(config: TrainConfig, store: Store) -> _Run:
    annotation = Annotation.resolve(store, config.annotation)
    spec = annotation.pool().env
    if config.env_id is not None and config.env_id != spec.env_id:
        raise InputError(f"annotation {annotation.ref} is of {spec.env_id}, not of --env {config.env_id}")
    alpha, estimate = resolve_alpha(config, annotation, store)
    adversarial = config.method not in ("bc", *LEARNED_REWARD)
    objective = make_objective(config.method, config.objective, alpha) if adversarial else None
    initial = resolve_initial_reward(config, annotation, store)
    inputs = [annotation] + ([estimate] if estimate else []) + ([initial] if initial else [])
    name = config.name or annotation.child_name(f"-{config.method}")
    unused = {key for key, methods in SETTINGS_USED.items() if config.method not in methods}
    # AIRL's log_probability came later: at its default, its runs keep their fingerprints
    plain = {k: v for k, v in config_dict(config, left_out_when_default=("airl.log_probability",)).items()
             if k not in unused} | {
        "annotation": annotation.ref, "name": name, "alpha_used": alpha, "alpha_estimate": estimate.ref if estimate else None}
    if initial is not None:
        plain["initial_reward"] = initial.ref
    fingerprint = Store.fingerprint(Policy.KIND, plain, inputs)
    return _Run(config, name, plain, inputs, objective, alpha, estimate, initial, fingerprint,
                checkpoint_path(store, fingerprint), spec.env_id)


def _train_and_write(runs: list[_Run], states: list[dict] | None, store: Store, progress: Progress
                     ) -> list[StageResult | Diverged]:
    """Train the seeds of ``runs`` (together, for the adversarial methods) and write each one's artifact."""
    config = runs[0].config
    annotation = runs[0].inputs[0]
    pool = annotation.pool()
    spec = pool.env
    info = spec.describe()
    gamma = annotation.gamma()
    seeds = [evaluation_seeds(r.config.seed, config.eval_episodes) for r in runs]
    start = time.perf_counter()
    # Each evaluation is a block of min(8, episodes) envs, as a solo run has always used (sampled
    # actions draw their noise per vector step); the seeds' blocks step together on every core.
    references = reference_returns(pool, spec, info, seeds)
    if config.method == "bc":
        with threads(config.adversarial.ppo.torch_threads):  # the run's threads: idle ones spin on a busy machine
            trained = [_train_bc(r.config, info, spec, gamma, s, reference)
                       for r, s, reference in zip(runs, seeds, references)]
    else:
        if config.method in LEARNED_REWARD:
            trainer, extras = _learned_reward_trainer(runs, info, spec, gamma, states, progress)
        else:
            demonstrations = {objectives.GAMMA_PLUS: gamma.plus, objectives.GAMMA_MINUS: gamma.minus}
            labelled = None
            if config.method == "gail-expert":  # trained one seed at a time (see run_seeds)
                demonstrations = {objectives.EXPERT: expert_transitions(pool, len(gamma.plus_episodes), config.seed)}
            if config.method == "cail":  # every demonstration, Γ− trajectories numbered after Γ+'s
                demonstrations = {objectives.DEMONSTRATIONS: both_sides(gamma)}
                labelled = [cail_labels(annotation, r.config.cail.labelled_fraction, r.config.seed) for r in runs]
            rows = ({key: demonstration_rows(v.observations, v.actions, v.trajectories) for key, v in demonstrations.items()}
                    if config.method in ("airl", "cail") else {key: v.features() for key, v in demonstrations.items()})
            trainer = AdversarialTrainer(info, rows, {key: v.trajectories for key, v in demonstrations.items()},
                                         [r.objective for r in runs], config.adversarial, config.steps,
                                         [r.config.seed for r in runs], airl=config.airl,
                                         labelled=labelled, confidence_learning_rate=config.cail.confidence_learning_rate)
            extras = [{"discriminator_sampling": config.adversarial.discriminator.sampling_for(runs[0].objective),
                       "demonstration_trajectories": {key: int(len(np.unique(v.trajectories)))
                                                      for key, v in demonstrations.items()}}] * len(runs)
        trained = _train_policy(runs, trainer, spec, seeds, references, states, progress, extras)
    finished = [i for i, t in enumerate(trained) if not isinstance(t, Diverged)]
    stochastic: list[tuple[float, float] | None] = [None] * len(trained)
    for i, outcome in zip(finished, evaluate_policies([trained[i].policy for i in finished], spec,
                                                      [seeds[i] for i in finished], deterministic=False)):
        stochastic[i] = outcome
    results: list[StageResult | Diverged] = []
    for planned, outcome, eval_seeds, reference, final_stochastic in zip(runs, trained, seeds, references, stochastic):
        if isinstance(outcome, Diverged):
            results.append(outcome)
            continue
        execution = {"seeds_together": [r.config.seed for r in runs]} if len(runs) > 1 else {}

        def write(draft: Draft, planned=planned, outcome=outcome, eval_seeds=eval_seeds, reference=reference,
                  final_stochastic=final_stochastic, execution=execution) -> None:
            _write_policy(draft, planned, outcome, eval_seeds, reference, final_stochastic, execution,
                          time.perf_counter() - start)

        artifact = store.create(Policy.KIND, planned.name, planned.plain, planned.inputs, write, environment_versions())
        if planned.checkpoint.is_file():
            planned.checkpoint.unlink()  # the artifact holds the result now
        results.append(StageResult(Policy.of(artifact), reused=False))
    return results


def _write_policy(draft: Draft, planned: _Run, trained: _Trained, seeds: list[int], reference: Reference,
                  final_stochastic: tuple[float, float], execution: dict[str, Any], wall_time_s: float) -> None:
    config, curve, episodes = planned.config, trained.curve, trained.episodes
    stochastic_mean, stochastic_std = final_stochastic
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
        "alpha": planned.alpha, **_alpha_provenance(planned.estimate),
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


def _train_bc(config: TrainConfig, info: EnvInfo, spec: EnvSpec, gamma, seeds: list[int],
              reference: Reference) -> _Trained:
    policy, fit = train_bc(info, gamma.plus.observations, gamma.plus.actions, config.bc, config.seed)
    (mean, std), = evaluate_policies([policy], spec, [seeds])
    curve = [{"step": 0, "eval_return_mean": mean, "eval_return_std": std,
              "eval_normalised_return": reference.normalise(mean, True), "train_return_last100": float("nan"),
              "discriminator_accuracy": float("nan")}]
    return _Trained(policy, curve, [], 0, 0.0, fit)


def _learned_reward_trainer(runs: list[_Run], info: EnvInfo, spec: EnvSpec, gamma, states: list[dict] | None,
                            progress: Progress) -> tuple[AdversarialTrainer, list[dict[str, Any]]]:
    """T-REX's or D-REX's reward, learned for every seed (or taken from their checkpoints),
    and the PPO loop on it; with each seed's record of how the reward was learned."""
    config = runs[0].config
    with threads(config.adversarial.ppo.torch_threads):  # the run's thread count, as PPO's updates have
        return _learned_reward(runs, info, spec, gamma, states, progress)


def _learned_reward(runs: list[_Run], info: EnvInfo, spec: EnvSpec, gamma, states: list[dict] | None,
                    progress: Progress) -> tuple[AdversarialTrainer, list[dict[str, Any]]]:
    config = runs[0].config
    seed_list = [r.config.seed for r in runs]
    include = config.preference.include_action
    rows = lambda t: t.features() if include else t.observations  # noqa: E731
    data = np.concatenate([rows(gamma.plus), rows(gamma.minus)])  # input statistics: the demonstrations'
    ensemble = RewardEnsemble(data.shape[1], data.mean(0), data.std(0) + 1e-6, config.preference, seed_list)
    if states is not None:  # the networks come from the checkpoints
        fitted = [s["trainer"]["discriminator"]["fit"] for s in states]
    elif config.method == "trex":  # every Γ+ trajectory is preferred to every Γ− one (the paper's T-REX)
        ranked = Ranked.from_groups([(1.0, split_rows(rows(gamma.plus), gamma.plus.trajectories)),
                                     (0.0, split_rows(rows(gamma.minus), gamma.minus.trajectories))])
        fitted = ensemble.fit(ranked, lambda done: progress("reward", done, config.preference.iterations))
    elif config.method == "ssrr":  # AIRL's policy and reward, noise, the fitted curve, regression
        initial = [r.initial for r in runs]
        rollouts = noisy_rollouts([p.load() for p in initial], seed_list, spec, config.noise_ranking,
                                  config.adversarial.ppo.n_workers)
        scored, curves = [], []
        for policy, mine in zip(initial, rollouts):
            shaped = load_reward(policy.reward_record())
            levels = np.array([level.epsilon for level in mine for _ in level.returns])
            returns = np.array([episode_return(shaped, np.vstack([o, last]), a) for level in mine
                                for o, last, a in zip(level.observations, level.last_observations, level.actions)])
            curve = fit_sigmoid(levels, returns)
            curves.append({"noise_levels": [level.epsilon for level in mine], "initial_returns": returns.tolist(),
                           "sigmoid": dataclasses.asdict(curve)})
            features = [f for level in mine for f in level.features(include)]
            scored.append(Ranked.from_groups([(float(curve(level)), [f]) for level, f in zip(levels, features)]))
        fitted = ensemble.fit(scored, lambda done: progress("reward", done, config.preference.iterations),
                              regression=True)
        fitted = [fit | curve | {"initial_reward": policy.ref} for fit, curve, policy in zip(fitted, curves, initial)]
    else:  # D-REX: clone Γ+, inject noise, rank by it
        clones = [train_bc(info, gamma.plus.observations, gamma.plus.actions, config.bc, seed) for seed in seed_list]
        rollouts = noisy_rollouts([policy for policy, _ in clones], seed_list, spec, config.noise_ranking,
                                  config.adversarial.ppo.n_workers)
        fitted = ensemble.fit([ranked_by_noise(r, config.noise_ranking, include) for r in rollouts],
                              lambda done: progress("reward", done, config.preference.iterations))
        fitted = [fit | {"bc_validation_nll": clone_fit["validation_nll"],
                         "noise_levels": [level.epsilon for level in mine],
                         "noise_returns_mean": [float(np.mean(level.returns)) for level in mine]}
                  for fit, (_, clone_fit), mine in zip(fitted, clones, rollouts)]
    trainer = AdversarialTrainer.on_learned_reward(info, LearnedReward(ensemble, info.obs_dim, fitted),
                                                   config.adversarial, config.steps, seed_list)
    trajectories = {"gamma_plus": len(np.unique(gamma.plus.trajectories)),
                    "gamma_minus": len(np.unique(gamma.minus.trajectories))}
    return trainer, [fit | {"demonstration_trajectories": trajectories} for fit in fitted]


def _train_policy(runs: list[_Run], trainer: AdversarialTrainer, spec: EnvSpec, seeds: list[list[int]],
                  references: list[Reference], states: list[dict] | None, progress: Progress,
                  extras: list[dict[str, Any]]) -> list[_Trained | Diverged]:
    """Run ``trainer``'s loop to the budget with evaluations and checkpoints; each seed's result."""
    config = runs[0].config
    k = len(runs)
    curves: list[list[dict[str, Any]]] = [[] for _ in runs]
    wall_before = 0.0
    if states is not None:
        trainer.load_state([s["trainer"] for s in states])
        curves, wall_before = [s["curve"] for s in states], states[0]["wall_time_s"]
    learner = trainer.learner
    next_eval = (curves[0][-1]["step"] + config.eval_every) if curves[0] else 0
    next_checkpoint = learner.steps + config.checkpoint_every
    start = time.perf_counter()
    wall = lambda: wall_before + time.perf_counter() - start  # noqa: E731
    stats: list[dict[str, float]] = [{} for _ in runs]
    ppo_config = config.adversarial.ppo
    total = learner.n_rollouts * ppo_config.n_envs * ppo_config.n_steps

    def evaluate_all() -> None:
        # every seed's deterministic policy on its own evaluation seeds, all in one vector of envs
        with VecEnv(spec, k * config.eval_episodes, ppo_config.n_workers) as envs:
            returns, _ = evaluate(learner.policy, spec, [s for run_seeds in seeds for s in run_seeds],
                                  deterministic=True, envs=envs)
        for i, (curve, reference) in enumerate(zip(curves, references)):
            mine = returns[i * config.eval_episodes:(i + 1) * config.eval_episodes]
            last100 = [e[1] for e in learner.episodes[i][-100:]]
            curve.append({"step": learner.steps, "eval_return_mean": float(mine.mean()), "eval_return_std": float(mine.std()),
                          "eval_normalised_return": reference.normalise(float(mine.mean()), True),
                          "train_return_last100": float(np.mean(last100)) if last100 else float("nan"),
                          "discriminator_accuracy": stats[i].get("discriminator_accuracy", float("nan"))})

    with VecEnv(spec, k * ppo_config.n_envs, ppo_config.n_workers) as envs:
        learner.start(envs)
        while not learner.finished and learner.alive.any():
            if learner.steps >= next_eval:
                evaluate_all()
                next_eval = learner.steps + config.eval_every
            stats = trainer.round(envs)
            alive = np.flatnonzero(learner.alive)
            progress("train", learner.steps, total,
                     **{"return": float(np.mean([learner.recent_return(i) for i in alive])) if len(alive) else float("nan"),
                        "steps_per_s": len(alive) * learner.steps / max(wall(), 1e-9),
                        "d_acc": float(np.mean([stats[i].get("discriminator_accuracy", np.nan) for i in alive])),
                        "eval": float(np.mean([curves[i][-1]["eval_return_mean"] for i in alive])) if curves[0] else float("nan"),
                        **({"seeds": len(alive)} if k > 1 else {})})
            if learner.steps >= next_checkpoint and not learner.finished:
                for i in alive:
                    _save_checkpoint(runs[i].checkpoint, {
                        "format": CHECKPOINT_FORMAT, "fingerprint": runs[i].fingerprint, "config": runs[i].plain,
                        "trainer": trainer.state(int(i)), "curve": curves[i], "wall_time_s": wall()})
                next_checkpoint = learner.steps + config.checkpoint_every
        evaluate_all()
    return [Diverged(r.config.seed, learner.diverged[i]) if i in learner.diverged else
            _Trained(learner.member(i), curves[i], learner.episodes[i], learner.steps, wall_before,
                     extras[i] | trainer.discriminator.summary(i),
                     reward_record(trainer.discriminator, i) if isinstance(trainer.discriminator, AIRLDiscriminator)
                     else None)
            for i, r in enumerate(runs)]
