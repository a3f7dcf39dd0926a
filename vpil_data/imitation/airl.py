"""AIRL: adversarial inverse reinforcement learning (Fu, Luo & Levine, ICLR 2018), on Γ+.

The discriminator has the disentangled form

    D(s, a, s') = exp f(s, a, s') / (exp f(s, a, s') + π(a|s)),
    f(s, a, s') = g(s, a) + γ h(s') − h(s)                          (AIRL, eq. 3-4)

so its logit is z = f − log π(a|s), and the policy's reward log D − log(1 − D) is that
same z, f − log π (the ``logit`` reward). ``state_only`` uses g(s) in place of g(s, a),
the paper's state-only reward (its section 5), which it recommends when the reward should
transfer. g and h are networks of the discriminator's shape (the vague-feedback paper gives
every method the same discriminator); h(s') counts 0 past the end of an episode (an
absorbing state), for the demonstrations and the policy alike: a pool keeps no state after
a time limit, and treating both sides the same keeps the end from telling them apart.

log π(a|s) is the current policy's: the policy's own rows carry it (the policy has not
changed since, in the loop's round); the demonstrations' are computed at each update with
``log_policy``, which the loop sets. By default, as the paper writes it, the policy's rows
carry the density of their sample before the env clipped it; ``clipped``
(:attr:`AIRLConfig.log_probability`) takes both sides' log π of the action as the
discriminator sees it, clipped to the bounds.

A row of a source is concat(s, a, s', end), and a policy row has log π(a|s) after it
(:func:`demonstration_rows`, :func:`policy_rows`); a is clipped to the action bounds, as
for every discriminator.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from vpil_data.errors import InputError
from vpil_data.formats.records import AIRL_REWARD_FORMAT as REWARD_FORMAT
from vpil_data.imitation import objectives
from vpil_data.imitation.discriminator import (DiscriminatorConfig, DiscriminatorTrainer, clipped_actions,
                                              demonstration_record)
from vpil_data.imitation.method import Batch, Online
from vpil_data.imitation.objectives import Objective
from vpil_data.kinds import Transitions
from vpil_data.nn import ACTIVATIONS, NormalisedMLP, StackedNormalisedMLP, member_state
from vpil_data.rl.ppo import PPO, Rollout

LOG_PROBABILITIES = ("sampled", "clipped")


@dataclass(frozen=True)
class AIRLConfig:
    """Settings of AIRL beyond the shared discriminator's.

    Attributes:
        state_only: the reward term is g(s) (the paper's state-only variant), not g(s, a).
        log_probability: which log π(a|s) enters the logit f − log π, and so the reward.
            ``sampled`` (the default, AIRL's letter): the density of the policy's sample
            before the env clips it to the action bounds. ``clipped``: of the action the env
            ran, for the policy's rows and the demonstrations' alike (the Gaussian's density
            inside the bounds, its mass beyond a bound at that bound; Fujita & Maeda 2018).
            With bounded actions the sampled −log π grows with the policy's std without limit
            while the env sees only saturated actions, so the reward pays the policy to widen;
            the clipped one stays bounded. Measured (docs/benchmarks.md, "The paper's other
            contenders"): ``clipped`` ended every run at a log std of +0.07..+0.37
            (``sampled``: +0.43..+1.87), but returns did not improve at 150k steps: Hopper
            falls at once with either form (the signed reward makes ending the episode pay),
            and on HalfCheetah the means moved both ways within the seeds' spread.
    """

    state_only: bool = False
    log_probability: str = field(default="sampled", metadata={"choices": LOG_PROBABILITIES})

    def validate(self) -> None:
        if self.log_probability not in LOG_PROBABILITIES:
            raise InputError(f"airl.log_probability must be one of {', '.join(LOG_PROBABILITIES)}, "
                             f"not {self.log_probability!r}")


LogPolicy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(K, n, obs_dim) raw observations and (K, n, act_dim) actions -> (K, n) log π(a|s), member by member."""


def demonstration_rows(observations: np.ndarray, actions: np.ndarray, trajectories: np.ndarray) -> np.ndarray:
    """concat(s, a, s', end) rows of a source's transitions (rows of one trajectory in order):
    s' is the next row's state; the last row of each trajectory ends it (end = 1, s' = s)."""
    last = np.append(trajectories[1:] != trajectories[:-1], True)
    following = np.where(last[:, None], observations, np.roll(observations, -1, axis=0))
    return np.concatenate([observations, actions, following, last[:, None]], axis=1).astype(np.float64)


def policy_rows(observations: np.ndarray, actions: np.ndarray, next_observations: np.ndarray, ends: np.ndarray,
                log_probs: np.ndarray) -> np.ndarray:
    """concat(s, a, s', end, log π(a|s)) rows of the policy's rollout, per seed: (K, n, ·) inputs."""
    following = np.where(ends[..., None] > 0, observations, next_observations)
    return np.concatenate([observations, actions, following, ends[..., None], log_probs[..., None]], axis=-1)


class ShapedReward(nn.Module):
    """K stacked pairs (g, h): (K, n, row) -> f(s, a, s') = g + γ (1 − end) h(s') − h(s)."""

    def __init__(self, g: Sequence[NormalisedMLP], h: Sequence[NormalisedMLP], obs_dim: int, act_dim: int,
                 gamma: float, state_only: bool) -> None:
        super().__init__()
        self.g, self.h = StackedNormalisedMLP(g), StackedNormalisedMLP(h)
        self.obs_dim, self.act_dim, self.gamma, self.state_only = obs_dim, act_dim, gamma, state_only

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        o, a = self.obs_dim, self.act_dim
        state, action, following, end = rows[..., :o], rows[..., o:o + a], rows[..., o + a:2 * o + a], rows[..., 2 * o + a]
        g = self.g(state if self.state_only else torch.cat([state, action], dim=-1))
        return g + self.gamma * (1 - end) * self.h(following) - self.h(state)


class AIRLDiscriminator(DiscriminatorTrainer):
    """K AIRL discriminators; a :class:`DiscriminatorTrainer` whose logit is f − log π.

    Args:
        sources: ``{gamma_plus: demonstration_rows(...)}``.
        trajectories, objective, config, seeds: as :class:`DiscriminatorTrainer`.
        obs_dim, act_dim: the env's.
        gamma: the discount of the shaping term (the policy learner's).
        state_only: g(s) rather than g(s, a).
    """

    def __init__(self, sources: dict[str, np.ndarray], trajectories: dict[str, np.ndarray],
                 objective: Objective | Sequence[Objective], config: DiscriminatorConfig, seeds: int | Sequence[int],
                 obs_dim: int, act_dim: int, gamma: float, state_only: bool) -> None:
        if config.gradient_penalty:
            raise InputError("AIRL's discriminator takes no gradient penalty (its logit includes log π)")
        self.obs_dim, self.act_dim, self.gamma, self.state_only = obs_dim, act_dim, gamma, state_only
        self.log_policy: LogPolicy | None = None
        self.clipped_log_probability = False  # log π of the action the env ran, not of PPO's sample
        super().__init__(sources, trajectories, objective, config, seeds)

    def follow(self, learner: PPO, clipped_log_probability: bool) -> None:
        """Score demonstrations with ``learner``'s log π (of the clipped action when asked)."""
        self.log_policy = functools.partial(learner.log_probability, clipped=clipped_log_probability)
        self.clipped_log_probability = clipped_log_probability

    def policy_samples(self, rollout: Rollout, learner: PPO) -> np.ndarray:
        """(K, n, policy_rows) of each member's rollout: (s, a, s', end, log π)."""
        observations, clipped = clipped_actions(rollout, learner)
        following = np.concatenate([rollout.raw_obs[1:], learner.obs[None]])  # s' (n_steps, K, n_envs, obs)
        per_seed = lambda x: np.swapaxes(x, 0, 1).reshape(x.shape[1], -1, *x.shape[3:])  # noqa: E731
        if self.clipped_log_probability:  # log π of the action the env ran
            with torch.no_grad():
                log_probs = self.log_policy(torch.as_tensor(observations), torch.as_tensor(clipped)).numpy()
        else:  # of the sample before clipping, as PPO drew it
            log_probs = per_seed(rollout.log_probs)
        return policy_rows(observations, clipped, per_seed(following), per_seed(rollout.dones), log_probs)

    def record(self, k: int) -> dict:
        return reward_record(self, k)

    def _network(self, data: np.ndarray, generators: list[torch.Generator]) -> nn.Module:
        o, a = self.obs_dim, self.act_dim
        states = data[:, :o]
        g_inputs = states if self.state_only else data[:, :o + a]
        stats = lambda x: (x.mean(0), x.std(0) + 1e-6) if self.config.normalize else (  # noqa: E731
            np.zeros(x.shape[1]), np.ones(x.shape[1]))
        layers, activation = self.config.hidden, ACTIVATIONS[self.config.activation]
        # g first, then h, each member's from its own generator
        pairs = [(NormalisedMLP(g_inputs.shape[1], layers, activation, *stats(g_inputs), generator),
                  NormalisedMLP(o, layers, activation, *stats(states), generator)) for generator in generators]
        return ShapedReward([g for g, _ in pairs], [h for _, h in pairs], o, a, self.gamma, self.state_only)

    def _logits(self, source: str, rows: torch.Tensor, network: Callable[[torch.Tensor], torch.Tensor] | None = None
                ) -> torch.Tensor:
        """z = f − log π; ``network`` computes f in place of the trainer's own (CAIL's look-ahead)."""
        if source == objectives.POLICY:  # log π rides with the policy's rows
            log_pi = rows[..., -1]
        else:
            if self.log_policy is None:
                raise RuntimeError("AIRL needs the policy's log-probabilities: set log_policy first")
            o, a = self.obs_dim, self.act_dim
            with torch.no_grad():
                log_pi = self.log_policy(rows[..., :o].double(), rows[..., o:o + a])
        return (network or self.network)(rows) - log_pi




def reward_record(discriminator: AIRLDiscriminator, k: int) -> dict:
    """Seed ``k``'s learned f and what rebuilds it: what a policy artifact of AIRL keeps
    (SSRR starts from it)."""
    config = discriminator.config
    return {"format": REWARD_FORMAT, "network": member_state(discriminator.network, k),
            "obs_dim": discriminator.obs_dim, "act_dim": discriminator.act_dim, "gamma": discriminator.gamma,
            "state_only": discriminator.state_only, "hidden": list(config.hidden), "activation": config.activation}


def load_reward(record: dict) -> ShapedReward:
    """The f of a :func:`reward_record`, as a one-member :class:`ShapedReward`.

    Raises:
        InputError: the record is not one.
    """
    if not isinstance(record, dict) or record.get("format") != REWARD_FORMAT:  # Policy.reward_record checks it
        raise InputError(f"not a {REWARD_FORMAT} record")
    o, a, state_only = record["obs_dim"], record["act_dim"], record["state_only"]
    layers, activation = tuple(record["hidden"]), ACTIVATIONS[record["activation"]]
    blank = lambda n: NormalisedMLP(n, layers, activation, np.zeros(n), np.ones(n))  # noqa: E731
    network = ShapedReward([blank(o if state_only else o + a)], [blank(o)], o, a, record["gamma"], state_only)
    network.load_state_dict({key: value[None] for key, value in record["network"].items()})
    return network


@torch.no_grad()
def episode_return(network: ShapedReward, observations: np.ndarray, actions: np.ndarray) -> float:
    """Σ_t f(s_t, a_t, s_{t+1}) of one episode (its T + 1 states), the end absorbing as in training."""
    ends = np.zeros((len(actions), 1))
    ends[-1] = 1.0  # h(s') of the last step is masked, as in training
    rows = np.concatenate([observations[:-1], actions, observations[1:], ends], axis=1)
    return float(network(torch.as_tensor(rows, dtype=torch.float32)[None]).sum())


def discriminator_sources(demonstrations: dict[str, Transitions]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Each demonstration source as AIRL's rows, and each row's trajectory."""
    return ({key: demonstration_rows(v.observations, v.actions, v.trajectories) for key, v in demonstrations.items()},
            {key: v.trajectories for key, v in demonstrations.items()})


def follow_learner(discriminator: AIRLDiscriminator, batch: Batch, trajectories: dict[str, np.ndarray]) -> Online:
    """An AIRL-form discriminator scoring with the batch's learner, as the loop's reward source."""
    config = batch.config
    discriminator.follow(batch.learner, config.airl.log_probability == "clipped")
    record = demonstration_record(config.adversarial.discriminator, batch.objectives[0], trajectories)
    return Online(discriminator, batch.objectives[0].reward, [record] * len(batch.configs))


def build(batch: Batch) -> Online:
    """AIRL on Γ+: its discriminator over the annotation's Γ+ and Γ− rows (the objective uses Γ+)."""
    config, learner = batch.config, batch.learner
    sources, trajectories = discriminator_sources({objectives.GAMMA_PLUS: batch.data.plus,
                                                   objectives.GAMMA_MINUS: batch.data.minus})
    discriminator = AIRLDiscriminator(sources, trajectories, batch.objectives, config.adversarial.discriminator,
                                      [seed + 1 for seed in learner.seeds], batch.info.obs_dim, batch.info.act_dim,
                                      config.adversarial.ppo.gamma, config.airl.state_only)
    return follow_learner(discriminator, batch, trajectories)
