"""The training loop of every method that takes env steps, with hooks in the manner of
Stable-Baselines3's ``learn(callback=...)``: :func:`learn` runs rounds of an
:class:`~vpil_data.imitation.adversarial.AdversarialTrainer` until its budget is spent,
and the callbacks do the rest: :class:`Evaluations` (the learning curve, every
``every`` env steps and at the end), :class:`ProgressReport`, :class:`Checkpoints`.

Also here: the evaluation's reference returns (a random policy is 0, the pool's expert
tier 1, each measured on the same seeds in the same action mode) and the checkpoint files
that ``--resume`` continues from.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

import vpil_schemas
from vpil_data.artifacts.store import full_disk_error, out_of_space
from vpil_data.envs.spec import EnvInfo, EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats.records import read_record
from vpil_data.imitation.adversarial import AdversarialTrainer, Part
from vpil_data.imitation.method import Batch, Method, Offline, Online
from vpil_data.kinds import EXPERT, Pool, Reference
from vpil_data.nn import threads
from vpil_data.rl.ppo import PPO
from vpil_data.rl.rollout import Block, evaluate, evaluate_blocks
from vpil_data.rl.vec_env import VecEnv

CHECKPOINT_FORMAT = "vpil-train-checkpoint/1"


@dataclass
class Trained:
    """What training left for one member's artifact to record (``diverged``: why its learner
    stopped being finite, and then nothing else)."""

    policy: Any
    curve: list[dict[str, Any]]
    episodes: list
    env_steps: int
    wall_time_s: float
    extra: dict[str, Any]
    reward: dict[str, Any] | None = None  # the learned reward an artifact keeps (AIRL's f), if any
    diverged: str | None = None
    final_stochastic: tuple[float, float] = (float("nan"), float("nan"))  # the final policy's, with sampled actions


def train(groups: Sequence[tuple[Method, Batch]], seeds: list[list[int]], references: list[Reference],
          save: Callable[[int, dict], None]) -> list[Trained]:
    """Train the members of ``groups`` (each a method and the batch of members it builds for):
    PPO on each group's reward source, every member of every group in one learner, with
    evaluations and checkpoints (``save(k, state)``: member ``k``'s resumable state); or one
    method's offline policies, evaluated once; then each final policy with sampled actions.

    Members are numbered group after group; ``seeds``, ``references``: per member, its
    evaluation seeds and reference. Several groups make a row (one per method and annotation);
    all of them must take env steps and share the learner's settings (the stage checks).
    """
    method, batch = groups[0]
    trained = (_train_online(groups, seeds, references, save) if method.takes_env_steps
               else _train_offline(method, batch, seeds, references))
    finished = [t for t in trained if t.diverged is None]
    for t, outcome in zip(finished, evaluate_policies([t.policy for t in finished], batch.spec,
                                                      [s for t, s in zip(trained, seeds) if t.diverged is None],
                                                      deterministic=False)):
        t.final_stochastic = outcome
    return trained


def _train_online(groups: Sequence[tuple[Method, Batch]], seeds: list[list[int]], references: list[Reference],
                  save: Callable[[int, dict], None]) -> list[Trained]:
    first = groups[0][1]
    config, ppo = first.config, first.config.adversarial.ppo
    configs = [c for _, batch in groups for c in batch.configs]
    learner = PPO(first.info, ppo, config.steps, [c.seed for c in configs])
    curves: list[list[dict[str, Any]]] = [[] for _ in configs]
    members = np.split(np.arange(len(configs)), np.cumsum([len(batch.configs) for _, batch in groups])[:-1])
    clock, built, parts = Clock(), [], []
    try:
        for (method, batch), mine in zip(groups, members):
            batch.learner = learner.of_members(mine)
            built.append(method.build(batch))
            parts.append(Part.of(mine, built[-1].source, batch.config.adversarial, built[-1].reward_kind))
        trainer = AdversarialTrainer(learner, parts)
        states = [s for _, batch in groups for s in (batch.states or [])]
        if states:
            trainer.load_state([s["trainer"] for s in states])
            curves, clock = [s["curve"] for s in states], Clock(states[0]["wall_time_s"])
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError) as error:
        if not any(batch.states for _, batch in groups):
            raise
        raise InputError(f"the checkpoint to resume is damaged ({type(error).__name__}: {error}); nothing was "
                         "resumed from it (remove it to start afresh)") from None
    evaluations = Evaluations(first.spec, seeds, references, config.eval_every, ppo.n_workers, curves)
    checkpoints = Checkpoints(config.checkpoint_every, lambda k: save(k, {
        "trainer": trainer.state(k), "curve": curves[k], "wall_time_s": clock()}), learner.steps)
    total = learner.n_rollouts * ppo.n_envs * ppo.n_steps
    with VecEnv(first.spec, len(configs) * ppo.n_envs, ppo.n_workers) as envs:
        learn(trainer, envs, [evaluations, ProgressReport(first.progress, total, clock, evaluations), checkpoints])
    trained = []
    for (_, batch), mine, made in zip(groups, members, built):
        for i, k in enumerate(mine):
            trained.append(Trained(None, [], [], 0, 0.0, {}, diverged=learner.diverged[k]) if k in learner.diverged else
                           Trained(learner.member(k), curves[k], learner.episodes[k], learner.steps, clock.before,
                                   made.extras[i] | made.source.summary(i), made.source.record(i)))
    return trained


def _train_offline(method: Method, batch: Batch, seeds: list[list[int]], references: list[Reference]) -> list[Trained]:
    """A method learned without env steps: its policies, each evaluated once (a one-row curve)."""
    with threads(batch.config.adversarial.ppo.torch_threads):  # the run's threads: idle ones spin on a busy machine
        built: Offline = method.build(batch)
        evaluations = evaluate_policies(built.policies, batch.spec, seeds)
    curves = [[{"step": 0, "eval_return_mean": mean, "eval_return_std": std,
                "eval_normalised_return": reference.normalise(mean, True), "train_return_last100": float("nan"),
                "discriminator_accuracy": float("nan")}] for (mean, std), reference in zip(evaluations, references)]
    return [Trained(policy, curve, [], 0, 0.0, extra) for policy, curve, extra in zip(built.policies, curves, built.extras)]


class Callback:
    """Hooks of :func:`learn`; each does nothing unless overridden."""

    def on_start(self, trainer: AdversarialTrainer) -> None:
        """After the learner has its envs, before the first round."""

    def on_round_start(self, trainer: AdversarialTrainer) -> None:
        """Before each round."""

    def on_round_end(self, trainer: AdversarialTrainer) -> bool:
        """After each round (its diagnostics in ``trainer.last_stats``); False stops the loop."""
        return True

    def on_end(self, trainer: AdversarialTrainer) -> None:
        """After the last round, the envs still open."""


def learn(trainer: AdversarialTrainer, envs: VecEnv, callbacks: Sequence[Callback] = ()) -> None:
    """Run ``trainer``'s rounds on ``envs`` until its budget is spent or no member is left alive.

    A stop request (Ctrl-C, SIGTERM) arrives as KeyboardInterrupt and unwinds through here;
    what a resumed run needs is in the last checkpoint.
    """
    learner = trainer.learner
    learner.start(envs)
    for callback in callbacks:
        callback.on_start(trainer)
    while not learner.finished and learner.alive.any():
        for callback in callbacks:
            callback.on_round_start(trainer)
        trainer.round(envs)
        if not all([callback.on_round_end(trainer) for callback in callbacks]):  # every hook runs
            break
    for callback in callbacks:
        callback.on_end(trainer)


class Clock:
    """Wall time of a run, counting the time before a resume."""

    def __init__(self, before: float = 0.0) -> None:
        self.before, self.start = before, time.perf_counter()

    def __call__(self) -> float:
        return self.before + time.perf_counter() - self.start


class Evaluations(Callback):
    """Each member's deterministic policy on its own evaluation seeds, every ``every`` env steps
    and at the end, all members' episodes in one vector of envs; the rows of its learning curve.

    Args:
        spec: the env.
        seeds: per member, its evaluation seeds.
        references: per member, the returns its curve is normalised against.
        every: env steps between evaluations.
        n_workers: env worker processes.
        curves: per member, the curve so far (a resumed run's); appended to.
    """

    def __init__(self, spec: EnvSpec, seeds: list[list[int]], references: list[Reference], every: int, n_workers: int,
                 curves: list[list[dict[str, Any]]]) -> None:
        self.spec, self.seeds, self.references, self.every, self.n_workers = spec, seeds, references, every, n_workers
        self.curves = curves
        self.next = (curves[0][-1]["step"] + every) if curves[0] else 0

    def on_round_start(self, trainer: AdversarialTrainer) -> None:
        if trainer.learner.steps >= self.next:
            self.evaluate(trainer)
            self.next = trainer.learner.steps + self.every

    def on_end(self, trainer: AdversarialTrainer) -> None:
        self.evaluate(trainer)

    def evaluate(self, trainer: AdversarialTrainer) -> None:
        learner, episodes = trainer.learner, len(self.seeds[0])
        with VecEnv(self.spec, len(self.seeds) * episodes, self.n_workers) as envs:
            returns, _ = evaluate(learner.policy, self.spec, [s for mine in self.seeds for s in mine],
                                  deterministic=True, envs=envs)
        for i, (curve, reference) in enumerate(zip(self.curves, self.references)):
            mine = returns[i * episodes:(i + 1) * episodes]
            last100 = [e[1] for e in learner.episodes[i][-100:]]
            curve.append({"step": learner.steps, "eval_return_mean": float(mine.mean()), "eval_return_std": float(mine.std()),
                          "eval_normalised_return": reference.normalise(float(mine.mean()), True),
                          "train_return_last100": float(np.mean(last100)) if last100 else float("nan"),
                          "discriminator_accuracy": trainer.last_stats[i].get("discriminator_accuracy", float("nan"))})


class ProgressReport(Callback):
    """The ``train`` task's progress after each round: steps, the alive members' mean recent
    return, throughput, discriminator accuracy and last evaluation."""

    def __init__(self, progress: Callable[..., None], total: int, clock: Clock, evaluations: Evaluations) -> None:
        self.progress, self.total, self.clock, self.evaluations = progress, total, clock, evaluations

    def on_round_end(self, trainer: AdversarialTrainer) -> bool:
        learner, curves, stats = trainer.learner, self.evaluations.curves, trainer.last_stats
        alive = np.flatnonzero(learner.alive)
        mean = lambda values: float(np.mean(values)) if len(alive) else float("nan")  # noqa: E731
        self.progress("train", learner.steps, self.total,
                      **{"return": mean([learner.recent_return(i) for i in alive]),
                         "steps_per_s": len(alive) * learner.steps / max(self.clock(), 1e-9),
                         "d_acc": float(np.mean([stats[i].get("discriminator_accuracy", np.nan) for i in alive])),
                         "eval": mean([curves[i][-1]["eval_return_mean"] for i in alive]) if curves[0] else float("nan"),
                         **({"members": len(alive)} if learner.n_seeds > 1 else {})})
        return True


class Checkpoints(Callback):
    """Every ``every`` env steps (not at the end), ``save(k)`` for each alive member ``k``."""

    def __init__(self, every: int, save: Callable[[int], None], steps: int) -> None:
        self.every, self.save, self.next = every, save, steps + every

    def on_round_end(self, trainer: AdversarialTrainer) -> bool:
        learner = trainer.learner
        if learner.steps >= self.next and not learner.finished:
            for k in np.flatnonzero(learner.alive):
                self.save(int(k))
            self.next = learner.steps + self.every
        return True


# -- what the curve is normalised against ------------------------------------------------------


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


# -- checkpoints ---------------------------------------------------------------------------------


def save_checkpoint(path: Path, payload: dict) -> None:
    """Write ``payload`` to ``path`` whole or not at all; a full disk is one line and leaves no partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.partial")  # each writer its own, even two forced runs
    try:
        torch.save(payload, partial)
        os.replace(partial, path)  # a kill mid-write leaves the previous checkpoint whole
    except (OSError, RuntimeError) as error:
        partial.unlink(missing_ok=True)
        if out_of_space(error, path.parent):
            raise full_disk_error(path.parent) from None
        raise


def load_checkpoint(path: Path, fingerprint: str, config: dict) -> dict:
    """A checkpoint of exactly this config, or a one-line error."""
    if not path.is_file():
        raise InputError(f"no checkpoint to resume at {path}")
    payload = read_record(path, CHECKPOINT_FORMAT, "training checkpoint")
    if payload.get("fingerprint") != fingerprint or not isinstance(payload.get("config"), dict):
        recorded = payload.get("config") if isinstance(payload.get("config"), dict) else {}
        differ = sorted(k for k in set(config) | set(recorded) if config.get(k) != recorded.get(k))
        raise InputError(f"{path} is a checkpoint of another config (differs in: {', '.join(differ) or 'inputs'})")
    problem = _checkpoint_problem(payload, config)
    if problem:
        raise InputError(f"{path} is damaged: {problem}; nothing was resumed from it (remove it to start afresh)")
    return payload


def _checkpoint_problem(payload: dict, config: dict) -> str | None:
    """What makes a checkpoint unfit to resume (its fingerprint matched, so this is an edit or
    damage); None if it is fit. Checked before any work, so no training ends in a traceback."""
    trainer, curve, wall = payload.get("trainer"), payload.get("curve"), payload.get("wall_time_s")
    learner = trainer.get("learner") if isinstance(trainer, dict) else None
    if not isinstance(learner, dict) or not isinstance(trainer.get("discriminator"), dict):
        return "it holds no trainer state (learner and reward source)"
    steps, rollouts = learner.get("steps"), learner.get("rollouts_done")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (steps, rollouts)):
        return "its learner's step count is not a whole number"
    ppo = config["adversarial"]["ppo"]
    rollout = ppo["n_envs"] * ppo["n_steps"]
    budget = -(-config["steps"] // rollout) * rollout
    if not 0 <= steps <= budget or steps != rollouts * rollout:
        return f"its learner is at step {steps} after {rollouts} rollouts of {rollout}, outside this config's {budget}"
    if not isinstance(wall, (int, float)) or isinstance(wall, bool) or not 0 <= wall < float("inf"):
        return "its wall time is not a finite number of seconds"
    columns = vpil_schemas.load("table-learning-curve")["required"]
    if not isinstance(curve, list) or not all(
            isinstance(row, dict) and set(row) == set(columns)
            and all(isinstance(row[c], (int, float)) and not isinstance(row[c], bool) for c in columns)
            for row in curve):
        return "its learning curve is not rows of the learning-curve table's numbers"
    if [row["step"] for row in curve] != sorted(row["step"] for row in curve) or any(row["step"] > steps for row in curve):
        return "its learning curve's steps are out of order or ahead of the learner"
    return None


class Interrupted(KeyboardInterrupt):
    """A training run stopped by Ctrl-C or SIGTERM; ``checkpoint`` is the file ``resume``
    continues from, or None when the run stopped before its first checkpoint."""

    def __init__(self, checkpoint: Path | None) -> None:
        super().__init__()
        self.checkpoint = checkpoint


def discard_checkpoint(path: Path) -> None:
    """Remove a finished run's checkpoint and its folder (unless another file is in it)."""
    path.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        path.parent.rmdir()


def checkpoint_path(root: Path, fingerprint: str) -> Path:
    """Where the run of ``fingerprint`` in the store at ``root`` checkpoints."""
    return root / ".runs" / fingerprint[:24] / "checkpoint.pt"
