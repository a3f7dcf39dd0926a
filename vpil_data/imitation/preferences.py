"""Reward learning from ranked trajectories: T-REX (Brown, Goo, Nagarajan & Niekum, ICML 2019).

A reward network r̂ is trained so that, for a pair of snippets (σ_i, σ_j) where σ_j comes
from the better-ranked trajectory, the Bradley–Terry model

    P(σ_j ≻ σ_i) = exp Σ_{s∈σ_j} r̂(s) / (exp Σ_{s∈σ_i} r̂(s) + exp Σ_{s∈σ_j} r̂(s))   (T-REX, eq. 1)

gives the ranking a high likelihood. Defaults are those of the authors' MuJoCo code
(github hiwonjoon/ICML2019-TREX, ``mujoco/preference_learning.py``): an ensemble of 3
networks of two 256-unit ReLU layers on the observation alone, 1,000 snippet pairs per
member (80 % for training), snippets of 40 steps started uniformly and independently in
each trajectory (the whole trajectory when shorter), 10 % of the training labels flipped,
an L2 penalty of 0.01 on the weights, Adam steps of 64 pairs at 1e-4. The policy's
reward is each member's r̂ divided by its running standard deviation, clipped to ±10, and
averaged over the members (the code's ``preference_normalized`` reward; its wrapper returns
the last member's reward alone, an evident slip that vpil does not copy).

Departures, each for a stated reason: 2,000 Adam steps per network, not the code's 10,000
(on this project's 2-core CPU machine one step of a 3-network ensemble on Hopper costs
about 0.2-0.4 s, so 10,000 steps take most of an hour per seed, longer than the policy's
own training at the budgets vpil benchmarks; 2,000 steps are 128 passes over the 800
training pairs; docs/benchmarks.md reports the held-out pair accuracy reached); inputs are standardised with the data's mean and
std (the authors feed raw observations; the scale of MuJoCo observations varies by two
orders of magnitude between joints), and r̂ scores the state in which the action was
taken, as the snippets it was trained on do (the code's wrapper scores the next state).

Who ranks what is the caller's: T-REX as the vague-feedback paper sets it ranks every Γ+
trajectory above every Γ− one; D-REX ranks rollouts by their injected noise
(:mod:`vpil_data.imitation.noise_ranking`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch
from torch.nn import functional as F

from vpil_data.errors import InputError
from vpil_data.imitation.discriminator import policy_state_actions
from vpil_data.imitation.method import Batch, Online
from vpil_data.kinds import Transitions
from vpil_data.nn import ACTIVATIONS, Adam, NormalisedMLP, StackedNormalisedMLP, member_state, threads
from vpil_data.rl.policy import RunningMeanStd
from vpil_data.rl.ppo import PPO, Rollout

LEARNED = "learned"
"""The reward kind of a learned (fixed) reward: it has one form, its own."""


@dataclass(frozen=True)
class PreferenceConfig:
    """Settings of T-REX reward learning (defaults: the authors' MuJoCo code).

    Attributes:
        ensemble: reward networks per seed; the policy's reward is their mean.
        hidden: hidden layer sizes of each network.
        activation: ``relu`` or ``tanh``.
        include_action: score (s, a) rather than s (the authors' default is s).
        pairs: snippet pairs drawn per network.
        validation: fraction of the pairs held out to measure ranking accuracy.
        snippet_length: steps per snippet (whole trajectory when shorter).
        label_noise: probability with which a training label is flipped at each step.
        l2: weight of the squared weights in the loss.
        iterations: Adam steps per network.
        batch_size: pairs per step.
        learning_rate: Adam's step size.
        reward_clip: the normalised reward is clipped to ± this.
    """

    ensemble: int = 3
    hidden: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    include_action: bool = False
    pairs: int = 1000
    validation: float = 0.2
    snippet_length: int = 40
    label_noise: float = 0.1
    l2: float = 0.01
    iterations: int = 2_000
    batch_size: int = 64
    learning_rate: float = 1e-4
    reward_clip: float = 10.0

    def validate(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise InputError(f"unknown reward activation {self.activation!r}: use {' or '.join(ACTIVATIONS)}")
        if min(self.ensemble, self.pairs, self.snippet_length, self.iterations, self.batch_size) < 1 or not self.hidden \
                or min(self.hidden) < 1:
            raise InputError("T-REX needs a positive ensemble, pairs, snippet length, iterations, batch size and layers")
        if not 0 < self.validation < 1 or not 0 <= self.label_noise < 0.5:
            raise InputError("T-REX needs validation in (0, 1) and label noise in [0, 0.5)")
        if self.pairs - max(1, int(self.pairs * self.validation)) < 1:
            raise InputError(f"T-REX's {self.pairs} pairs leave none to train on after the validation share")
        if self.l2 < 0 or self.learning_rate <= 0 or self.reward_clip <= 0:
            raise InputError("T-REX needs l2 >= 0 and a positive learning rate and reward clip")


@dataclass(frozen=True)
class Ranked:
    """Trajectories with a rank each (higher is better); pairs are drawn between different ranks.

    Attributes:
        features: (n, dim) rows of every trajectory, one after another.
        starts: (T + 1,) where each trajectory's rows begin, and the end.
        ranks: (T,) one number per trajectory.
        min_margin: pairs are drawn from trajectories whose ranks differ by at least this
            (and by more than 0).
    """

    features: np.ndarray
    starts: np.ndarray
    ranks: np.ndarray
    min_margin: float = 0.0

    @classmethod
    def from_groups(cls, groups: Sequence[tuple[float, Sequence[np.ndarray]]], min_margin: float = 0.0) -> "Ranked":
        """From (rank, [trajectory rows, ...]) groups."""
        trajectories = [(rank, rows) for rank, group in groups for rows in group if len(rows)]
        ranks = np.array([rank for rank, _ in trajectories], float)
        if len(ranks) == 0 or np.ptp(ranks) <= 0 or np.ptp(ranks) < min_margin:
            raise InputError("ranking needs trajectories of at least two ranks that differ by the margin")
        lengths = [len(rows) for _, rows in trajectories]
        return cls(np.concatenate([rows for _, rows in trajectories]).astype(np.float32),
                   np.concatenate([[0], np.cumsum(lengths)]), ranks, min_margin)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.starts)


def split_rows(features: np.ndarray, trajectories: np.ndarray) -> list[np.ndarray]:
    """The rows of each trajectory id of a :class:`~vpil_data.kinds.pool.Transitions`, in id order."""
    order = np.argsort(trajectories, kind="stable")
    _, first = np.unique(trajectories[order], return_index=True)
    return np.split(features[order], first[1:])


def snippet_pairs(ranked: Ranked, count: int, length: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` snippet pairs, the second of each from the better-ranked trajectory.

    Two trajectories whose ranks differ (by ``ranked.min_margin`` at least) are drawn
    uniformly; in each, a snippet of ``length`` steps starts uniformly (the whole trajectory
    when it is shorter).

    Returns:
        rows (count, 2, length): indices into ``ranked.features``; mask (count, 2, length):
        1 where the index is part of the snippet.
    """
    ranks, lengths = ranked.ranks, ranked.lengths
    apart = lambda i, j: ranks[i] != ranks[j] and abs(ranks[i] - ranks[j]) >= ranked.min_margin  # noqa: E731
    rows = np.zeros((count, 2, length), dtype=np.int64)
    mask = np.zeros((count, 2, length), dtype=np.float32)
    for p in range(count):
        i, j = rng.choice(len(ranks), 2, replace=False)
        while not apart(i, j):
            i, j = rng.choice(len(ranks), 2, replace=False)
        if ranks[i] > ranks[j]:
            i, j = j, i
        for side, t in enumerate((i, j)):
            span = min(length, int(lengths[t]))
            start = ranked.starts[t] + rng.integers(lengths[t] - span + 1)
            rows[p, side, :span] = np.arange(start, start + span)
            mask[p, side, :span] = 1.0
    return rows, mask


def snippet_targets(ranked: Ranked, rows: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(pairs, 2): each snippet's share of its trajectory's rank taken as a return (rank × L / T)."""
    trajectory = np.searchsorted(ranked.starts, rows[..., 0], side="right") - 1
    return (ranked.ranks[trajectory] * mask.sum(-1) / ranked.lengths[trajectory]).astype(np.float32)


def bradley_terry_loss(worse: torch.Tensor, better: torch.Tensor) -> torch.Tensor:
    """−log P(better ≻ worse) under T-REX's eq. 1, from the snippets' predicted returns
    (elementwise: softplus(worse − better))."""
    return F.softplus(worse - better)


class RewardEnsemble:
    """The reward networks of K seeds, ``ensemble`` each, as one stack of K × ensemble members.

    Member ``k * ensemble + m`` is seed k's network m: its parameters come from a private
    generator of (seed, m), its pairs and batches from a numpy generator of the same, so a
    seed's networks do not depend on the seeds trained beside it.
    """

    def __init__(self, in_dim: int, mean: np.ndarray, std: np.ndarray, config: PreferenceConfig,
                 seeds: Sequence[int]) -> None:
        config.validate()
        self.config, self.seeds = config, [int(s) for s in seeds]
        self.keys = [(seed, m) for seed in self.seeds for m in range(config.ensemble)]
        self.network = StackedNormalisedMLP([
            NormalisedMLP(in_dim, config.hidden, ACTIVATIONS[config.activation], mean, std,
                          torch.Generator().manual_seed(int(np.random.SeedSequence([seed, m, 0x7E1]).generate_state(1)[0])))
            for seed, m in self.keys])

    def fit(self, ranked: Ranked | Sequence[Ranked], progress: Callable[[int], None] | None = None,
            regression: bool = False) -> list[dict[str, float]]:
        """Train every member on its own pairs; returns each seed's held-out pair accuracy and
        last training loss (means over its members).

        Args:
            ranked: the trajectories, one :class:`Ranked` for every seed or one per seed
                (D-REX ranks each seed's own rollouts).
            progress: called with the number of steps done, every 100 steps.
            regression: fit each snippet's predicted return to its trajectory's rank taken as a
                return, scaled by the snippet's share of the trajectory (SSRR's regression onto
                the noise–performance curve), instead of T-REX's ranking loss; no label noise.
        """
        config, size = self.config, self.config.ensemble
        per_seed = [ranked] * len(self.seeds) if isinstance(ranked, Ranked) else list(ranked)
        if len(per_seed) != len(self.seeds):
            raise ValueError(f"{len(per_seed)} rankings for {len(self.seeds)} seeds")
        offsets = np.concatenate([[0], np.cumsum([len(r.features) for r in per_seed])])
        rngs = [np.random.default_rng([seed, m, 0x7E2]) for seed, m in self.keys]
        drawn = [snippet_pairs(per_seed[i // size], config.pairs, config.snippet_length, rng)
                 for i, rng in enumerate(rngs)]
        n_val = max(1, int(config.pairs * config.validation))
        rows = torch.as_tensor(np.stack([r + offsets[i // size] for i, (r, _) in enumerate(drawn)]))  # (members, pairs, 2, L)
        mask = torch.as_tensor(np.stack([m for _, m in drawn]))
        targets = (torch.as_tensor(np.stack([snippet_targets(per_seed[i // size], r, m) for i, (r, m) in enumerate(drawn)]))
                   if regression else None)
        features = torch.as_tensor(np.concatenate([r.features for r in per_seed]))
        members = len(self.keys)
        weights = [p for name, p in self.network.named_parameters() if name.endswith("weight")]
        optimiser = Adam(self.network.parameters(), lr=config.learning_rate)
        n_train = config.pairs - n_val
        loss = torch.zeros(members)
        for step in range(config.iterations):
            picks = np.stack([rng.choice(n_train, min(config.batch_size, n_train), replace=False) + n_val
                              for rng in rngs])
            worse, better = self._returns(features, rows, mask, torch.as_tensor(picks))
            if regression:
                wanted = targets[torch.arange(members)[:, None], torch.as_tensor(picks)]  # (members, batch, 2)
                loss = ((worse - wanted[..., 0]).pow(2) + (better - wanted[..., 1]).pow(2)).mean(-1) / 2
            else:
                flips = torch.as_tensor(np.stack([rng.random(picks.shape[1]) < config.label_noise for rng in rngs]))
                worse, better = torch.where(flips, better, worse), torch.where(flips, worse, better)
                loss = bradley_terry_loss(worse, better).mean(-1)
            penalty = sum(w.pow(2).flatten(1).sum(-1) for w in weights)
            optimiser.zero_grad()
            (loss + config.l2 * penalty).sum().backward()  # members share no parameter
            optimiser.step()
            if progress is not None and (step + 1) % 100 == 0:
                progress(step + 1)
        with torch.no_grad():
            worse, better = self._returns(features, rows, mask, torch.arange(n_val).expand(members, n_val))
            accuracy = (better > worse).float().mean(-1)
        return [{"reward_validation_accuracy": float(accuracy[k * size:(k + 1) * size].mean()),
                 "reward_train_loss": float(loss[k * size:(k + 1) * size].detach().mean())}
                for k in range(len(self.seeds))]

    def _returns(self, features: torch.Tensor, rows: torch.Tensor, mask: torch.Tensor, picks: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's predicted snippet returns of its pairs ``picks``: (members, batch) twice."""
        members = torch.arange(len(self.keys))[:, None]
        chosen, weight = rows[members, picks], mask[members, picks]  # (members, batch, 2, L)
        rewards = self.network(features[chosen.flatten(1)]).view(chosen.shape)
        sums = (rewards * weight).sum(-1)
        return sums[..., 0], sums[..., 1]

    @torch.no_grad()
    def rewards(self, x: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(K, ensemble, n) raw rewards of each seed's networks on its (K, n, dim) rows."""
        x = torch.as_tensor(x, dtype=torch.float32)
        size = self.config.ensemble
        repeated = x.repeat_interleave(size, dim=0)
        return self.network(repeated).view(len(self.seeds), size, -1)

    def member_states(self, k: int) -> list[dict[str, torch.Tensor]]:
        size = self.config.ensemble
        return [member_state(self.network, i) for i in range(k * size, (k + 1) * size)]


class LearnedReward:
    """A fixed learned reward in the policy loop, as a discriminator would give one.

    Each network's reward is divided by the standard deviation of all the rewards it has
    given so far (a running estimate, per seed and network) and clipped to ± ``reward_clip``;
    the seed's reward is the mean over its networks. ``update`` learns nothing (the reward
    is fixed), so the loop's discriminator step is a no-op.
    """

    sampling = "transition"

    def __init__(self, ensemble: RewardEnsemble, obs_dim: int, fitted: Sequence[dict[str, float]]) -> None:
        self.ensemble, self.obs_dim, self.fitted = ensemble, obs_dim, list(fitted)
        k, size = len(ensemble.seeds), ensemble.config.ensemble
        self.scales = [[RunningMeanStd(1) for _ in range(size)] for _ in range(k)]

    def inputs(self, samples: np.ndarray) -> np.ndarray:
        """What the networks score of the loop's concat(s, a) rows: s alone unless ``include_action``."""
        return samples if self.ensemble.config.include_action else samples[..., :self.obs_dim]

    def policy_samples(self, rollout: Rollout, learner: PPO) -> np.ndarray:
        """(K, n, obs + act) concat(s, a) of each member's rollout; :meth:`inputs` keeps what the networks score."""
        return policy_state_actions(rollout, learner)

    def update(self, samples: np.ndarray, weights=None) -> list[dict[str, float]]:
        return [{} for _ in self.ensemble.seeds]

    def record(self, k: int) -> None:
        return None  # the networks are in the checkpoint; the artifact keeps the policy and the fit

    def reward(self, samples: np.ndarray, kind: str = LEARNED) -> np.ndarray:
        """(K, n): each seed's normalised, clipped ensemble-mean reward of its (K, n, dim) rows."""
        if kind != LEARNED:
            raise InputError(f"a learned reward has one form; got reward {kind!r}")
        raw = self.ensemble.rewards(self.inputs(samples)).numpy()  # (K, ensemble, n)
        clip = self.ensemble.config.reward_clip
        out = np.empty_like(raw)
        for k, row in enumerate(self.scales):
            for m, rms in enumerate(row):
                rms.update(raw[k, m][:, None])
                out[k, m] = np.clip(raw[k, m] / np.sqrt(rms.var[0] + 1e-8), -clip, clip)
        return out.mean(1)

    def summary(self, k: int) -> dict[str, object]:
        return {}

    def state(self, k: int = 0) -> dict[str, Any]:
        return {"networks": self.ensemble.member_states(k), "scales": [rms.state() for rms in self.scales[k]],
                "fit": self.fitted[k]}

    def load_state(self, states: dict | Sequence[dict]) -> None:
        states = [states] if isinstance(states, dict) else list(states)
        size = self.ensemble.config.ensemble
        with torch.no_grad():
            for key, value in self.ensemble.network.state_dict().items():
                for k, state in enumerate(states):
                    for m in range(size):
                        value[k * size + m].copy_(state["networks"][m][key])
        self.scales = [[RunningMeanStd.from_state(saved) for saved in state["scales"]] for state in states]
        self.fitted = [state["fit"] for state in states]


Fit = Callable[[RewardEnsemble, Callable[[Transitions], np.ndarray]], list[dict[str, Any]]]
"""A method's reward learning: fits the ensemble (one network set per member), returns each member's record."""


def learned_reward(batch: Batch, fit: Fit) -> Online:
    """A reward learned by ``fit`` (or taken from the members' checkpoints), as the loop's
    fixed reward source; the ensemble's inputs are standardised by the demonstrations' (Γ±)."""
    config, data = batch.config, batch.data
    with threads(config.adversarial.ppo.torch_threads):  # the run's thread count, as PPO's updates have
        include = config.preference.include_action
        rows = lambda t: t.features() if include else t.observations  # noqa: E731
        inputs = np.concatenate([rows(data.plus), rows(data.minus)])
        ensemble = RewardEnsemble(inputs.shape[1], inputs.mean(0), inputs.std(0) + 1e-6, config.preference, batch.seeds)
        if batch.states is not None:  # the networks come from the checkpoints
            fitted = [s["trainer"]["discriminator"]["fit"] for s in batch.states]
        else:
            fitted = fit(ensemble, rows)
        source = LearnedReward(ensemble, batch.info.obs_dim, fitted)
    trajectories = {"gamma_plus": len(np.unique(data.plus.trajectories)),
                    "gamma_minus": len(np.unique(data.minus.trajectories))}
    return Online(source, LEARNED, [f | {"demonstration_trajectories": trajectories} for f in fitted])


def reward_progress(batch: Batch) -> Callable[[int], None]:
    """Reward learning's steps, reported as the ``reward`` task."""
    return lambda done: batch.progress("reward", done, batch.config.preference.iterations)


def build_trex(batch: Batch) -> Online:
    """T-REX as the paper sets it: every Γ+ trajectory is preferred to every Γ− one."""

    def fit(ensemble: RewardEnsemble, rows: Callable[[Transitions], np.ndarray]) -> list[dict[str, Any]]:
        plus, minus = batch.data.plus, batch.data.minus
        ranked = Ranked.from_groups([(1.0, split_rows(rows(plus), plus.trajectories)),
                                     (0.0, split_rows(rows(minus), minus.trajectories))])
        return ensemble.fit(ranked, reward_progress(batch))

    return learned_reward(batch, fit)
