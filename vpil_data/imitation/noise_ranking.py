"""Rankings without a ranker: D-REX (Brown, Goo & Niekum, CoRL 2019).

D-REX clones a policy from the demonstrations (here: behaviour cloning on Γ+), runs it
with ε-greedy noise injected at a schedule of ε levels (with probability ε a step's action
is uniform in the action bounds, otherwise the cloned policy's), and ranks the rollouts by
their noise: less noise is better (the paper's assumption that performance degrades with
noise). T-REX then learns a reward from those rankings
(:mod:`vpil_data.imitation.preferences`) and PPO trains on it.

Defaults are the authors' MuJoCo code (github dsbrown1331/CoRL2019-DREX,
``mujoco/bc_noise_dataset.py``): ε in 0, 0.05, ..., 0.95, five rollouts per level, the
cloned policy's mean action. Snippet pairs are drawn from two different levels at least
``min_margin`` apart (the code has the same knob; vpil's default 0 keeps every pair of
distinct levels, since the default's value is not in that file).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.formats.episode import state_action
from vpil_data.imitation.bc import train_bc
from vpil_data.imitation.method import Batch, Online
from vpil_data.imitation.preferences import Ranked, RewardEnsemble, learned_reward, reward_progress
from vpil_data.rl.policy import Actor
from vpil_data.rl.rollout import Block, EpisodeRecord, run_blocks


@dataclass(frozen=True)
class NoiseRankingConfig:
    """Settings of D-REX's noise-injected rankings.

    Attributes:
        levels: the ε schedule; each level's rollouts rank above those of every larger ε.
        rollouts_per_level: episodes run at each level.
        min_margin: snippet pairs come from levels at least this far apart.
    """

    levels: tuple[float, ...] = tuple(round(0.05 * i, 2) for i in range(20))
    rollouts_per_level: int = 5
    min_margin: float = 0.0

    def validate(self) -> None:
        if len(set(self.levels)) < 2 or not all(0 <= level <= 1 for level in self.levels):
            raise InputError("D-REX needs at least two distinct noise levels, each in [0, 1]")
        if self.rollouts_per_level < 1 or self.min_margin < 0:
            raise InputError("D-REX needs rollouts_per_level >= 1 and min_margin >= 0")
        if self.min_margin >= max(self.levels) - min(self.levels):
            raise InputError(f"D-REX's min_margin {self.min_margin} leaves no pair of noise levels")


class EpsilonGreedy:
    """``policy`` with ε-greedy noise: each step, with probability ε, a uniform action in the bounds.

    Both draws (whether to explore, and the random action) come from the generator the
    rollout gives, so a rollout is reproducible from its action seed.
    """

    def __init__(self, policy: Actor, epsilon: float, low: np.ndarray, high: np.ndarray) -> None:
        self.policy, self.epsilon, self.low, self.high = policy, float(epsilon), low, high

    def act(self, obs: np.ndarray, deterministic: bool = True, generator: torch.Generator | None = None) -> np.ndarray:
        chosen = self.policy.act(obs, deterministic=True, generator=generator)
        explore = torch.rand(len(obs), generator=generator, dtype=torch.float64).numpy() < self.epsilon
        uniform = torch.rand((len(obs), len(self.low)), generator=generator, dtype=torch.float64).numpy()
        return np.where(explore[:, None], self.low + uniform * (self.high - self.low), chosen)


@dataclass(frozen=True)
class LevelRollouts:
    """One noise level's rollouts: per rollout, the states in which an action was taken
    (T, obs_dim), the state after the last action (obs_dim), the actions the env executed
    (T, act_dim) and the env return."""

    epsilon: float
    observations: list[np.ndarray]
    last_observations: list[np.ndarray]
    actions: list[np.ndarray]
    returns: list[float]

    def features(self, include_action: bool) -> list[np.ndarray]:
        """Each rollout's rows as a reward network scores them: s, or concat(s, a)."""
        return [state_action(o, a) if include_action else o for o, a in zip(self.observations, self.actions)]


def rollout_seeds(seed: int, count: int) -> list[int]:
    """Env seeds of a run's noise-injected rollouts: a stream apart from training's and evaluation's."""
    return np.random.SeedSequence([seed, 0xD4E]).generate_state(count).tolist()


def noisy_rollouts(policies: Sequence[Actor], seeds: Sequence[int], spec: EnvSpec, config: NoiseRankingConfig,
                   n_workers: int | None = None) -> list[list["LevelRollouts"]]:
    """Every level's rollouts of each seed's cloned policy, all stepped in one vector of envs.

    Returns, per seed, one :class:`LevelRollouts` per level, in the schedule's order.
    """
    config.validate()
    info = spec.describe()
    blocks = []
    for policy, seed in zip(policies, seeds):
        env_seeds = rollout_seeds(seed, len(config.levels) * config.rollouts_per_level)
        for i, level in enumerate(config.levels):
            mine = env_seeds[i * config.rollouts_per_level:(i + 1) * config.rollouts_per_level]
            action_seed = int(np.random.SeedSequence([seed, i, 0xD4F]).generate_state(1)[0])
            blocks.append(Block(EpsilonGreedy(policy, level, info.action_low, info.action_high), mine, True,
                                action_seed, n_envs=config.rollouts_per_level))
    found: list[dict[int, EpisodeRecord]] = [{} for _ in blocks]
    for b, episode in run_blocks(blocks, spec, record=True, n_workers=n_workers):
        found[b][episode.index] = episode
    levels = len(config.levels)
    per_seed = []
    for s in range(len(policies)):
        rows = []
        for i, level in enumerate(config.levels):
            episodes = [found[s * levels + i][j] for j in range(config.rollouts_per_level)]
            rows.append(LevelRollouts(level, [e.observations[:-1] for e in episodes],
                                      [e.observations[-1] for e in episodes], [e.actions for e in episodes],
                                      [e.total_return for e in episodes]))
        per_seed.append(rows)
    return per_seed


def ranked_by_noise(rollouts: Sequence[LevelRollouts], config: NoiseRankingConfig, include_action: bool) -> Ranked:
    """One seed's rollouts (:func:`noisy_rollouts`) as T-REX's ranked trajectories: rank −ε."""
    return Ranked.from_groups([(-level.epsilon, level.features(include_action)) for level in rollouts],
                              config.min_margin)


def build_drex(batch: Batch) -> Online:
    """D-REX: clone Γ+ (one clone per member), roll the clones out at the noise schedule, rank
    the rollouts by their noise, learn T-REX's reward from that ranking."""
    config, seeds = batch.config, batch.seeds

    def fit(ensemble: RewardEnsemble, rows) -> list[dict]:
        plus = batch.data.plus
        clones = [train_bc(batch.info, plus.observations, plus.actions, config.bc, seed) for seed in seeds]
        rollouts = noisy_rollouts([policy for policy, _ in clones], seeds, batch.spec, config.noise_ranking,
                                  config.adversarial.ppo.n_workers)
        include = config.preference.include_action
        fitted = ensemble.fit([ranked_by_noise(r, config.noise_ranking, include) for r in rollouts],
                              reward_progress(batch))
        return [fit | {"bc_validation_nll": clone_fit["validation_nll"],
                       "noise_levels": [level.epsilon for level in mine],
                       "noise_returns_mean": [float(np.mean(level.returns)) for level in mine]}
                for fit, (_, clone_fit), mine in zip(fitted, clones, rollouts)]

    return learned_reward(batch, fit)
