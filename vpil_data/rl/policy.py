"""The policies that artifacts store, each acting on raw observations: PPO's Gaussian
actor-critic (with the observation normaliser that travels with it) and ARS's linear
policy; :func:`load_policy` reads either from its file."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from vpil_data.artifacts.hashing import plain
from vpil_data.errors import InputError
from vpil_data.nn import ACTIVATIONS, StackedLinear, linear, member_state, mlp, stack_mlp

CHECKPOINT_FORMAT = "vpil-policy/1"
LINEAR_FORMAT = "vpil-linear-policy/1"
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)


@dataclass(frozen=True)
class PolicyConfig:
    """Network shape of a Gaussian actor-critic.

    Attributes:
        pi_layers: hidden sizes of the actor.
        vf_layers: hidden sizes of the critic (ignored when ``shared_trunk``).
        activation: ``"tanh"`` or ``"relu"``.
        shared_trunk: actor and critic share the hidden layers (OpenAI baselines' PPO2, as
            the reference COMPILER uses) instead of two separate networks (SB3, CleanRL).
        log_std_init: initial log standard deviation of the state-independent Gaussian.
        ortho_init: orthogonal initialisation (gains sqrt(2), 0.01 actor, 1 critic).
    """

    pi_layers: tuple[int, ...] = (64, 64)
    vf_layers: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    shared_trunk: bool = False
    log_std_init: float = 0.0
    ortho_init: bool = True

    def validate(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise InputError(f"policy.activation {self.activation!r}: choose from {', '.join(ACTIVATIONS)}")
        for name, layers in (("pi_layers", self.pi_layers), ("vf_layers", self.vf_layers)):
            if not layers or min(layers) < 1 or max(layers) > 65536:
                raise InputError(f"policy.{name} {list(layers)}: give one or more layer widths from 1 to 65536")


class RunningMeanStd:
    """Running mean and variance (Chan et al.'s parallel update), as VecNormalize keeps them."""

    def __init__(self, dim: int) -> None:
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = 1e-4

    def update(self, batch: np.ndarray) -> None:
        batch = batch.reshape(-1, self.mean.shape[0]) if self.mean.ndim else batch.reshape(-1)
        b_mean, b_var, b_count = batch.mean(0), batch.var(0), batch.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_count
        self.mean = self.mean + delta * b_count / total
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.var = m2 / total
        self.count = total

    def state(self) -> dict[str, Any]:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": float(self.count)}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "RunningMeanStd":
        rms = cls(len(state["mean"]))
        rms.mean, rms.var, rms.count = np.asarray(state["mean"]), np.asarray(state["var"]), state["count"]
        return rms


class ActorCritic(nn.Module):
    """Gaussian policy with a state-independent log std, plus a value head.

    Observations are normalised inside :meth:`normalise` with a frozen copy of the
    running statistics, so a saved policy acts on raw env observations.

    Args:
        obs_dim, act_dim: observation and action widths.
        config: network shape.
        clip_obs: normalised observations are clipped to ±this.
        generator: where the initial parameters come from; ``None`` is torch's global
            generator. Every layer is first drawn as ``nn.Linear`` draws it and the
            orthogonal initialisation then redraws the weights, as it always has, so a
            seed gives the parameters it gave when the learners seeded the global generator.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: PolicyConfig, clip_obs: float = 10.0,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        self.obs_dim, self.act_dim, self.config, self.clip_obs = obs_dim, act_dim, config, clip_obs
        activation = ACTIVATIONS[config.activation]
        self.pi_body = mlp([obs_dim, *config.pi_layers], activation, generator)
        self.vf_body = None if config.shared_trunk else mlp([obs_dim, *config.vf_layers], activation, generator)
        vf_width = config.pi_layers[-1] if config.shared_trunk else config.vf_layers[-1]
        self.mean_head = linear(config.pi_layers[-1], act_dim, generator)
        self.value_head = linear(vf_width, 1, generator)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(config.log_std_init)))
        self.register_buffer("obs_mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("obs_std", torch.ones(obs_dim, dtype=torch.float64))
        self.normalise_obs = False
        if config.ortho_init:
            for module in [*self.pi_body, *(self.vf_body or [])]:
                if isinstance(module, nn.Linear):
                    nn.init.orthogonal_(module.weight, np.sqrt(2), generator=generator)
                    nn.init.zeros_(module.bias)
            for head, gain in ((self.mean_head, 0.01), (self.value_head, 1.0)):
                nn.init.orthogonal_(head.weight, gain, generator=generator)
                nn.init.zeros_(head.bias)

    def set_normaliser(self, rms: RunningMeanStd | None) -> None:
        self.normalise_obs = rms is not None
        if rms is not None:
            self.obs_mean.copy_(torch.as_tensor(rms.mean))
            self.obs_std.copy_(torch.as_tensor(np.sqrt(rms.var + 1e-8)))

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw float64 observations -> float32 network inputs."""
        if self.normalise_obs:
            obs = ((obs - self.obs_mean) / self.obs_std).clamp(-self.clip_obs, self.clip_obs)
        return obs.float()

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised inputs -> (action mean, value)."""
        hidden = self.pi_body(x)
        value_hidden = hidden if self.vf_body is None else self.vf_body(x)
        return self.mean_head(hidden), self.value_head(value_hidden).squeeze(-1)

    def log_prob(self, mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Log density of ``actions`` under N(mean, exp(log_std)^2), summed over action dims.

        Written out rather than through ``torch.distributions``: the argument checks of
        ``Normal`` cost more than the network on small batches.
        """
        z = (actions - mean) * torch.exp(-self.log_std)
        return (-0.5 * z.pow(2) - self.log_std - _HALF_LOG_2PI).sum(-1)

    def entropy(self) -> torch.Tensor:
        return (0.5 + _HALF_LOG_2PI + self.log_std).sum()

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False, generator: torch.Generator | None = None) -> np.ndarray:
        """Actions for a batch of raw observations (unclipped; the env slice clips)."""
        mean, _ = self(self.normalise(torch.as_tensor(obs)))
        if deterministic:
            return mean.numpy().astype(np.float64)
        noise = torch.randn(mean.shape, generator=generator)
        return (mean + noise * self.log_std.exp()).numpy().astype(np.float64)

    # -- checkpoints ---------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Any]:
        """Everything needed to rebuild the policy; plain types and tensors only."""
        return {
            "format": CHECKPOINT_FORMAT,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "clip_obs": self.clip_obs,
            "normalise_obs": self.normalise_obs,
            "policy_config": plain(self.config),
            "state_dict": {k: v.detach().clone() for k, v in self.state_dict().items()},
        }

    @classmethod
    def from_checkpoint(cls, data: dict[str, Any]) -> "ActorCritic":
        if data.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"not a {CHECKPOINT_FORMAT} checkpoint")
        raw = data["policy_config"]
        config = PolicyConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
        # The loaded state replaces the initial parameters: draw those from a throwaway
        # generator so loading a policy leaves the global one alone.
        policy = cls(data["obs_dim"], data["act_dim"], config, data["clip_obs"], generator=torch.Generator())
        policy.load_state_dict(data["state_dict"])
        policy.normalise_obs = data["normalise_obs"]
        return policy

    def save(self, path: Path) -> None:
        torch.save(self.checkpoint(), path)

    @classmethod
    def load(cls, path: Path) -> "ActorCritic":
        """A saved policy; a file that is not one is a one-line :class:`InputError` (loaded as
        data only: a policy file never runs code)."""
        policy = load_policy(path)
        if not isinstance(policy, cls):
            raise InputError(f"{path}: holds a {type(policy).__name__}, not a Gaussian actor-critic")
        return policy


class StackedActorCritic(nn.Module):
    """K independent :class:`ActorCritic` members, their parameters stacked, evaluated at once.

    What one batched op does here, K small ones would do apart: on small networks each op
    costs torch's fixed overhead, so K learners update for little more than one. Member k's
    results do not depend on the others or on K (:class:`~vpil_data.nn.StackedLinear`). The
    state_dict is the members' own, keys unchanged, each value with a leading K dimension.

    Args:
        members: the initial policies (one config), e.g. each built from its seed.
    """

    def __init__(self, members: Sequence[ActorCritic]) -> None:
        super().__init__()
        first = members[0]
        self.obs_dim, self.act_dim, self.config, self.clip_obs = first.obs_dim, first.act_dim, first.config, first.clip_obs
        self.pi_body = stack_mlp([m.pi_body for m in members])
        self.vf_body = None if first.vf_body is None else stack_mlp([m.vf_body for m in members])
        self.mean_head = StackedLinear.stack([m.mean_head for m in members])
        self.value_head = StackedLinear.stack([m.value_head for m in members])
        self.log_std = nn.Parameter(torch.stack([m.log_std.detach() for m in members]))
        self.register_buffer("obs_mean", torch.stack([m.obs_mean for m in members]))
        self.register_buffer("obs_std", torch.stack([m.obs_std for m in members]))
        self.normalise_obs = first.normalise_obs

    @property
    def n_members(self) -> int:
        return self.log_std.shape[0]

    def set_normaliser(self, k: int, rms: RunningMeanStd | None) -> None:
        self.normalise_obs = rms is not None
        if rms is not None:
            self.obs_mean[k].copy_(torch.as_tensor(rms.mean))
            self.obs_std[k].copy_(torch.as_tensor(np.sqrt(rms.var + 1e-8)))

    def normalise(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw (K, n, obs_dim) float64 observations -> float32 network inputs."""
        if self.normalise_obs:
            obs = ((obs - self.obs_mean[:, None]) / self.obs_std[:, None]).clamp(-self.clip_obs, self.clip_obs)
        return obs.float()

    # (K, n, obs_dim) normalised inputs -> (action means (K, n, act_dim), values (K, n)): the
    # same layers as a member's, stacked
    forward = ActorCritic.forward

    def log_prob(self, mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(K, n) log densities; as :meth:`ActorCritic.log_prob`, member by member."""
        log_std = self.log_std[:, None]
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z.pow(2) - log_std - _HALF_LOG_2PI).sum(-1)

    def clipped_log_prob(self, mean: torch.Tensor, actions: torch.Tensor, low: np.ndarray, high: np.ndarray
                         ) -> torch.Tensor:
        """(K, n) log-likelihoods of ``actions`` as the env ran them, clipped to [low, high]
        (Fujita & Maeda 2018, "Clipped Action Policy Gradient"): a dimension inside the bounds
        has the Gaussian's log density, one at a bound the log of the Gaussian's mass beyond it.

        Unlike the density of the sample before clipping, this stays bounded as the std grows:
        past the bounds a wider Gaussian only moves mass onto them, which the env cannot tell
        from a narrower one that reaches them.
        """
        log_std = self.log_std[:, None]
        inverse_std = torch.exp(-log_std)
        low, high = (torch.as_tensor(b, dtype=actions.dtype) for b in (low, high))
        inside = -0.5 * ((actions - mean) * inverse_std).pow(2) - log_std - _HALF_LOG_2PI
        below = torch.special.log_ndtr((low - mean) * inverse_std)  # log P(sample <= low)
        above = torch.special.log_ndtr((mean - high) * inverse_std)  # log P(sample >= high)
        return torch.where(actions <= low, below, torch.where(actions >= high, above, inside)).sum(-1)

    def entropy(self) -> torch.Tensor:
        """(K,) entropies of the members' Gaussians."""
        return (0.5 + _HALF_LOG_2PI + self.log_std).sum(-1)

    def member(self, k: int) -> ActorCritic:
        """Member ``k`` as a stand-alone :class:`ActorCritic` (a copy)."""
        policy = ActorCritic(self.obs_dim, self.act_dim, self.config, self.clip_obs, generator=torch.Generator())
        policy.load_state_dict(member_state(self, k))
        policy.normalise_obs = self.normalise_obs
        return policy

    def load_member(self, k: int, data: dict[str, Any]) -> None:
        """Set member ``k`` from an :meth:`ActorCritic.checkpoint` dict."""
        with torch.no_grad():
            for key, value in self.state_dict().items():
                value[k].copy_(data["state_dict"][key])
        self.normalise_obs = data["normalise_obs"]

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = True, generator: torch.Generator | None = None) -> np.ndarray:
        """Mean actions for raw observations (K * n, obs_dim), member k acting on rows
        k*n .. (k+1)*n - 1 (so :func:`~vpil_data.rl.rollout.evaluate` runs every member at once).

        A diverged member's NaN actions come out as zeros, to upset no physics.
        """
        if not deterministic:
            raise ValueError("sampled actions need a generator per member: act with member(k)")
        x = self.normalise(torch.as_tensor(obs).reshape(self.n_members, -1, self.obs_dim))
        return np.nan_to_num(self(x)[0].reshape(len(obs), self.act_dim).numpy().astype(np.float64))


class LinearPolicy:
    """a = M · (s − μ) / σ: ARS's linear policy on normalised raw observations.

    Its sampled mode adds a Gaussian of std ``action_noise`` times the half-width of the
    action range; the env clips actions to the bounds in either mode.

    Args:
        obs_dim, act_dim: observation and action widths.
        action_low, action_high: the env's action bounds (for the sampled mode's scale).
        action_noise: std of the sampled mode's noise, as a fraction of the half-width.
    """

    def __init__(self, obs_dim: int, act_dim: int, action_low: np.ndarray, action_high: np.ndarray,
                 action_noise: float) -> None:
        self.obs_dim, self.act_dim, self.action_noise = obs_dim, act_dim, float(action_noise)
        self.weight = np.zeros((act_dim, obs_dim))  # M_0 = 0 (Algorithm 2, line 1)
        self.obs_mean, self.obs_std = np.zeros(obs_dim), np.ones(obs_dim)
        self.action_low, self.action_high = np.asarray(action_low, float), np.asarray(action_high, float)

    def set_normaliser(self, rms: RunningMeanStd) -> None:
        self.obs_mean, self.obs_std = rms.mean.copy(), np.sqrt(rms.var + 1e-8)

    def normalise(self, obs: np.ndarray) -> np.ndarray:
        return (obs - self.obs_mean) / self.obs_std

    def act(self, obs: np.ndarray, deterministic: bool = False, generator: torch.Generator | None = None) -> np.ndarray:
        """Actions for a batch of raw observations (unclipped; the env slice clips)."""
        actions = self.normalise(np.asarray(obs, dtype=np.float64)) @ self.weight.T
        if deterministic:
            return actions
        noise = torch.randn(actions.shape, generator=generator, dtype=torch.float64).numpy()
        return actions + noise * (self.action_noise * (self.action_high - self.action_low) / 2)

    def checkpoint(self) -> dict[str, Any]:
        """Everything needed to rebuild the policy; plain types and tensors only."""
        return {"format": LINEAR_FORMAT, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "action_noise": self.action_noise,
                **{k: torch.as_tensor(getattr(self, k)).clone()
                   for k in ("weight", "obs_mean", "obs_std", "action_low", "action_high")}}

    @classmethod
    def from_checkpoint(cls, data: dict[str, Any]) -> "LinearPolicy":
        if data.get("format") != LINEAR_FORMAT:
            raise ValueError(f"not a {LINEAR_FORMAT} checkpoint")
        policy = cls(data["obs_dim"], data["act_dim"], data["action_low"].numpy(), data["action_high"].numpy(),
                     data["action_noise"])
        policy.weight, policy.obs_mean, policy.obs_std = (data[k].numpy().astype(np.float64).copy()
                                                          for k in ("weight", "obs_mean", "obs_std"))
        if policy.weight.shape != (policy.act_dim, policy.obs_dim) or policy.obs_mean.shape != (policy.obs_dim,):
            raise ValueError("linear policy arrays do not match its dims")
        return policy


Actor = ActorCritic | LinearPolicy
"""Anything vpil stores that acts: a PPO actor-critic or an ARS linear policy, each on raw observations."""
_FORMATS: dict[str, type[ActorCritic] | type[LinearPolicy]] = {CHECKPOINT_FORMAT: ActorCritic, LINEAR_FORMAT: LinearPolicy}


def policy_from_checkpoint(data: dict[str, Any]) -> Actor:
    """Rebuild whichever policy ``data`` (a ``checkpoint()`` dict) holds."""
    kind = _FORMATS.get(data.get("format")) if isinstance(data, dict) else None
    if kind is None:
        raise ValueError("not a vpil policy checkpoint")
    return kind.from_checkpoint(data)


def load_policy(path: Path) -> Actor:
    """A saved policy of either kind; a file that is not one is a one-line :class:`InputError`
    (loaded as data only: a policy file never runs code)."""
    try:
        return policy_from_checkpoint(torch.load(path, weights_only=True))
    except Exception as error:  # noqa: BLE001 - torch raises many kinds; its advice to unpickle is not ours
        raise InputError(f"{path}: not a readable vpil policy file ({type(error).__name__})") from None
