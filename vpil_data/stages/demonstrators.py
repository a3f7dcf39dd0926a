"""Stage 1: train an RL agent on the true reward and keep tiers of demonstrators.

Like the paper's Table 1, a demonstrators artifact holds an expert and non-experts of
graded quality. One training run provides all of them: checkpoints are taken along the
way, each is screened over a few episodes, the best is the expert and, for each target
fraction (by default the paper's Table-1 ratio for the env, :data:`PAPER_TIER_FRACTIONS`),
the checkpoint whose return is nearest to that fraction of the expert's becomes a
non-expert. Each tier's return is then measured on fresh seeds over ``eval_episodes``
episodes.

The learner is PPO or ARS (:mod:`vpil_data.rl.ars`, with the ARS paper's per-env settings
by default); a config's per-env defaults are filled in before it is fingerprinted, so the
manifest says what ran.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from vpil_data.artifacts.store import Draft, Store, slug
from vpil_data.envs.spec import EnvSpec, environment_versions
from vpil_data.errors import InputError
from vpil_data.formats.tables import write_table
from vpil_data.kinds import EXPERT, Demonstrators
from vpil_data.kinds.base import TierSummary
from vpil_data.kinds.demonstrators import (CHECKPOINTS_FILE, MODE_COLUMNS, POLICIES_FOLDER, TIERS_FILE,
                                           TRAINING_EPISODES_FILE, tier_names, tier_warnings)
from vpil_data.rl import ars, ppo
from vpil_data.rl.policy import policy_from_checkpoint
from vpil_data.rl.rollout import evaluate
from vpil_data.rl.vec_env import VecEnv
from vpil_data.rl.training import TrainResult
from vpil_data.stages.base import Diverged, Progress, StageResult, check_seeds, config_dict, holding, no_progress

PAPER_TIER_FRACTIONS: dict[str, tuple[float, float]] = {
    # Table 1 of the paper: each non-expert's return over the expert's, rounded
    "Hopper-v5": (0.32, 0.50), "Swimmer-v5": (0.46, 0.62), "Walker2d-v5": (0.13, 0.24), "HalfCheetah-v5": (0.33, 0.54),
}
"""Default ``tier_fractions`` of the paper's four envs."""
OTHER_TIER_FRACTIONS = (0.3, 0.5)
"""Default ``tier_fractions`` of every other env."""
EXPERT_SCORES = ("mean", "steady")
"""How checkpoints are ranked for the expert (:attr:`DemonstratorsConfig.expert_score`)."""


@dataclass(frozen=True)
class DemonstratorsConfig:
    """Settings of ``vpil demonstrators train``.

    Attributes:
        env_id, env_kwargs: the env (kwargs as sorted key/value pairs).
        steps: env steps of training.
        seed: seeds training, screening and evaluation (each from its own stream).
        algo: the RL algorithm: ``ppo`` or ``ars`` (Augmented Random Search, linear policies).
        ppo: PPO settings (see :data:`vpil_data.rl.ppo.PRESETS`); used when ``algo`` is ppo.
        ars: ARS settings; by default the ARS paper's for the env (:data:`vpil_data.rl.ars.PRESETS`).
        n_checkpoints: checkpoints taken, evenly spaced over training, plus the initial policy.
        tier_fractions: non-expert targets as fractions of the expert's return, lowest first:
            ``non-expert-1`` is nearest to the first. By default the paper's Table-1 ratios for
            its four envs (Hopper 0.32,0.5; Swimmer 0.46,0.62; Walker2d 0.13,0.24; HalfCheetah
            0.33,0.54), else 0.3,0.5.
        screen_episodes: episodes per checkpoint to rank them.
        expert_score: how the screened checkpoints are ranked for the expert: ``mean`` (their
            mean return) or ``steady`` (mean minus standard deviation: a gait that falls now and
            then, a few bad episodes among good ones, ranks below a slightly slower one that
            never falls). Non-experts are always picked by their mean.
        eval_episodes: episodes per tier for the reported mean ± std.
        deterministic: measure returns with the mean action (default: sampled actions, as
            the pool is collected).
        name: the artifact's name (default ``<env>-<algo>``).
    """

    env_id: str
    env_kwargs: tuple[tuple[str, object], ...] = ()
    steps: int = 1_000_000
    seed: int = 0
    algo: str = field(default="ppo", metadata={"choices": ("ppo", "ars")})
    ppo: ppo.PPOConfig = field(default_factory=ppo.PPOConfig)
    ars: ars.ARSConfig | None = None
    n_checkpoints: int = 20
    tier_fractions: tuple[float, ...] | None = None
    screen_episodes: int = 10
    expert_score: str = field(default="mean", metadata={"choices": EXPERT_SCORES})
    eval_episodes: int = 20
    deterministic: bool = False
    name: str | None = None

    @property
    def env(self) -> EnvSpec:
        return EnvSpec(self.env_id, tuple(self.env_kwargs))

    @property
    def artifact_name(self) -> str:
        return self.name or slug(f"{self.env_id}-{self.algo}")

    def resolved(self) -> "DemonstratorsConfig":
        """This config with its per-env defaults filled in (tier fractions; ARS settings for ars)."""
        fractions = self.tier_fractions or PAPER_TIER_FRACTIONS.get(self.env_id, OTHER_TIER_FRACTIONS)
        settings = (self.ars or ars.preset(self.env_id)) if self.algo == "ars" else None
        return replace(self, tier_fractions=tuple(fractions), ars=settings)

    @property
    def n_workers(self) -> int | None:
        """Env-stepping processes of the chosen learner (also used for screening)."""
        return self.ars.n_workers if self.algo == "ars" and self.ars else self.ppo.n_workers

    def validate(self) -> None:
        if self.algo not in ("ppo", "ars"):
            raise InputError(f"unknown algo {self.algo!r}: vpil trains demonstrators with ppo or ars")
        if self.steps < 1:
            raise InputError(f"--steps must be positive, got {self.steps}")
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        if self.n_checkpoints < len(self.tier_fractions) + 1:
            raise InputError(f"n_checkpoints must be at least {len(self.tier_fractions) + 1} to fill every tier")
        fractions = list(self.tier_fractions)
        if not fractions or any(not 0 < f < 1 for f in fractions) or fractions != sorted(set(fractions)):
            raise InputError("tier fractions must be distinct, increasing and inside (0, 1)")
        if self.expert_score not in EXPERT_SCORES:
            raise InputError(f"unknown expert score {self.expert_score!r}: one of {', '.join(EXPERT_SCORES)}")
        if self.screen_episodes < 1 or self.eval_episodes < 2:
            raise InputError("screen_episodes must be >= 1 and eval_episodes >= 2 (for a std)")
        self.ppo.validate()
        if self.ars is not None:
            self.ars.validate()

    def check_budget(self) -> None:
        """The step budget must give every tier a checkpoint of its own (checked once the store
        has taken the draft, so an unwritable store is reported first)."""
        if self.algo == "ars":  # an iteration's length varies; each ends at most one checkpoint
            return
        rollout = self.ppo.n_envs * self.ppo.n_steps
        rollouts = -(-self.steps // rollout)
        if rollouts < len(self.tier_fractions):  # each rollout ends at most one checkpoint
            raise InputError(f"--steps {self.steps} is {rollouts} PPO rollout(s) of {rollout} steps, too few checkpoints "
                             f"for {len(self.tier_fractions) + 1} tiers: give --steps of at least "
                             f"{len(self.tier_fractions) * rollout}")


def select_tiers(steps: list[int], screen_means: list[float], fractions: tuple[float, ...],
                 expert_scores: list[float] | None = None) -> dict[str, tuple[int, float]]:
    """Pick checkpoint indices: the best one (by ``expert_scores``, by default the means), then
    for each fraction the one whose mean is nearest to that fraction of the expert's mean.

    Non-experts come from checkpoints *before* the expert's while there are enough of them:
    an earlier stage of the same learner is worse by construction, as in the paper's
    evenly spaced checkpoints, while a later one is often as good as the best and only
    screened lower on a few noisy episodes (seen on Hopper: a "50 %" tier at the expert's
    return). Returns ``{tier: (checkpoint index, target fraction)}``. A checkpoint serves
    one tier only.
    """
    means = np.asarray(screen_means)
    scores = means if expert_scores is None else np.asarray(expert_scores)
    best = max(range(len(means)), key=lambda i: (scores[i], steps[i]))
    chosen = {EXPERT: (best, 1.0)}
    used = {best}
    earlier = [i for i in range(len(means)) if steps[i] < steps[best]]
    pool = earlier if len(earlier) >= len(fractions) else [i for i in range(len(means)) if i != best]
    for k, fraction in enumerate(fractions):
        target = fraction * means[best]
        candidates = [i for i in pool if i not in used]
        pick = min(candidates, key=lambda i: (abs(means[i] - target), steps[i]))
        chosen[f"non-expert-{k + 1}"] = (pick, fraction)
        used.add(pick)
    return chosen


def run(config: DemonstratorsConfig, store: Store, progress: Progress = no_progress, force: bool = False) -> StageResult:
    """Train, screen checkpoints, measure tiers; write a ``demonstrators`` artifact."""
    result, = run_seeds([config], store, progress, force)
    if isinstance(result, Diverged):
        raise result
    return result


def run_seeds(configs: list[DemonstratorsConfig], store: Store, progress: Progress = no_progress,
              force: bool = False) -> list[StageResult | Diverged]:
    """:func:`run` of every config (they differ in their seed only), the learners trained
    together in one process; each seed's artifact is the one its solo run writes (its metrics
    also record the batch). Seeds whose artifact exists are reused."""
    check_seeds([c.seed for c in configs])
    configs = [c.resolved() for c in configs]
    for config in configs:
        config.validate()
    if len({replace(c, seed=0) for c in configs}) > 1:
        raise InputError("seeds trained together must share every setting but the seed")
    info = configs[0].env.describe()  # unknown ids and non-Box action spaces fail here, before any work
    # expert_score came later: left out at its default, every earlier artifact keeps its fingerprint
    plains = [config_dict(c, ("expert_score",)) | {"name": c.artifact_name} for c in configs]
    fingerprints = [Store.fingerprint(Demonstrators.KIND, plain, []) for plain in plains]
    results: dict[int, StageResult | Diverged] = {}
    with holding(store, Demonstrators, [(c.artifact_name, f) for c, f in zip(configs, fingerprints)], force) as existing:
        results.update(existing)
        todo = [i for i in range(len(configs)) if i not in results]
        if todo:
            configs[0].check_budget()
            streams = {i: [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(configs[i].seed).spawn(3)]
                       for i in todo}
            trained = _train([configs[i] for i in todo], [streams[i][0] for i in todo], progress)
            together = {"seeds_together": [configs[i].seed for i in todo]} if len(todo) > 1 else {}
            for i, (result, checkpoints) in zip(todo, trained):
                if isinstance(result, str):
                    results[i] = Diverged(configs[i].seed, result)
                    continue
                _, screen_seed, eval_seed = streams[i]

                def write(draft: Draft, config=configs[i], result=result, checkpoints=checkpoints,
                          screen_seed=screen_seed, eval_seed=eval_seed) -> None:
                    _measure_tiers(draft, config, info, result, checkpoints, screen_seed, eval_seed, progress)
                    draft.metrics.update(together)

                artifact = store.create(Demonstrators.KIND, configs[i].artifact_name, plains[i], [], write,
                                        environment_versions())
                results[i] = StageResult(Demonstrators.of(artifact), reused=False)
    return [results[i] for i in range(len(configs))]


def _train(configs: list[DemonstratorsConfig], train_seeds: list[int], progress: Progress
           ) -> list[tuple[TrainResult | str, list[tuple[int, dict]]]]:
    """Every config's learner, trained together; each one's result (or why it diverged) and checkpoints."""
    config = configs[0]
    checkpoints: list[list[tuple[int, dict]]] = [[] for _ in configs]
    every = config.steps // config.n_checkpoints
    if config.algo == "ppo":
        every = max(config.ppo.n_envs * config.ppo.n_steps, every)
    learner = ppo if config.algo == "ppo" else ars
    results = learner.train_seeds(
        config.env, config.ppo if config.algo == "ppo" else config.ars, config.steps, train_seeds,
        progress=lambda step, stats: progress("train", step, config.steps, **stats),
        checkpoint_every=every,
        on_checkpoint=lambda k, step, policy: checkpoints[k].append((step, policy.checkpoint())),
    )
    return list(zip(results, checkpoints))


def _measure_tiers(draft: Draft, config: DemonstratorsConfig, info, result: TrainResult,
                   checkpoints: list[tuple[int, dict]], screen_seed: int, eval_seed: int, progress: Progress) -> None:
    """Screen the checkpoints, pick the tiers, measure them; write the artifact's files."""
    env = config.env
    steps = [s for s, _ in checkpoints]
    policies = [policy_from_checkpoint(c) for _, c in checkpoints]
    # One set of env workers for all screening and evaluation episodes, not one per checkpoint.
    with VecEnv(env, min(8, max(config.screen_episodes, config.eval_episodes)), config.n_workers) as envs:
        screen_seeds = np.random.default_rng(screen_seed).integers(0, 2**31 - 1, config.screen_episodes)
        screened = []
        for k, policy in enumerate(policies):
            returns, _ = evaluate(policy, env, screen_seeds, deterministic=config.deterministic,
                                  action_seed=screen_seed + k, envs=envs)
            screened.append(returns)
            progress("screen", k + 1, len(policies), step=steps[k], ret=float(returns.mean()))
        write_table(draft.path / CHECKPOINTS_FILE, "checkpoints", {
            "step": steps, "return_mean": [r.mean() for r in screened],
            "return_std": [r.std() for r in screened], "episodes": [len(r) for r in screened],
        })

        means = [r.mean() for r in screened]
        scores = means if config.expert_score == "mean" else [r.mean() - r.std() for r in screened]
        chosen = select_tiers(steps, means, config.tier_fractions, scores)
        (draft.path / POLICIES_FOLDER).mkdir()
        eval_seeds = np.random.default_rng(eval_seed).integers(0, 2**31 - 1, config.eval_episodes)
        table = {name: [] for name in ("tier", "checkpoint_step", "target_fraction", "return_mean", "return_std",
                                       "return_min", "return_max", "episodes", "length_mean", "policy_file",
                                       *MODE_COLUMNS)}
        for k, tier in enumerate(tier_names(len(config.tier_fractions))):
            index, fraction = chosen[tier]
            policy_file = f"{POLICIES_FOLDER}/{tier}.pt"
            torch.save(checkpoints[index][1], draft.path / policy_file)
            # Both action modes on the same seeds, so a learner evaluated either way has its own 1.
            by_mode = {deterministic: evaluate(policies[index], env, eval_seeds, deterministic=deterministic,
                                               action_seed=eval_seed + k, envs=envs)
                       for deterministic in (config.deterministic, not config.deterministic)}
            returns, lengths = by_mode[config.deterministic]
            progress("evaluate", k + 1, len(chosen), tier=tier, ret=float(returns.mean()))
            for column, value in zip(table, (tier, steps[index], fraction, returns.mean(), returns.std(), returns.min(),
                                             returns.max(), len(returns), lengths.mean(), policy_file,
                                             by_mode[True][0].mean(), by_mode[True][0].std(),
                                             by_mode[False][0].mean(), by_mode[False][0].std())):
                table[column].append(value)
    write_table(draft.path / TIERS_FILE, "tiers", table)
    write_table(draft.path / TRAINING_EPISODES_FILE, "training-episodes", {
        "step": [e[0] for e in result.episodes], "return": [e[1] for e in result.episodes],
        "length": [e[2] for e in result.episodes],
    })
    draft.metrics.update({
        "env_steps": result.env_steps,
        "train_wall_time_s": round(result.wall_time_s, 2),
        "train_steps_per_s": round(result.steps_per_second, 1),
        "obs_dim": info.obs_dim,
        "act_dim": info.act_dim,
        "tiers": {t: {"checkpoint_step": s, "return_mean": m, "return_std": d}
                  for t, s, m, d in zip(table["tier"], table["checkpoint_step"], table["return_mean"], table["return_std"])},
        "tier_warnings": tier_warnings({t: TierSummary(m, d) for t, m, d in
                                        zip(table["tier"], table["return_mean"], table["return_std"])}),
    })


def parse_fractions(text: str) -> tuple[float, ...]:
    """``"0.3,0.5"`` -> ``(0.3, 0.5)``; the config validates the values."""
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise InputError(f"tier fractions must be comma-separated numbers, got {text!r}") from None
