"""Proximal Policy Optimisation for continuous control, in one file (CleanRL style).

Schulman et al. 2017, with the details that matter in practice (Huang et al. 2022, "The
37 implementation details of PPO"): GAE, per-minibatch advantage normalisation, clipped
surrogate, optional value clipping, gradient-norm clipping, running observation and
return normalisation as SB3's VecNormalize does it, and value bootstrapping at time-limit
truncations.

The settings (:class:`PPOConfig`) express both the RL Zoo's tuned hyperparameters and the
reference COMPILER's big-batch PPO2 ones; see :func:`preset`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from vpil_data.artifacts.hashing import plain
from vpil_data.envs.spec import EnvInfo, EnvSpec
from vpil_data.errors import InputError
from vpil_data.nn import use_threads
from vpil_data.rl.policy import ActorCritic, PolicyConfig, RunningMeanStd
from vpil_data.rl.training import CheckpointFn, ProgressFn, TrainResult
from vpil_data.rl.vec_env import VecEnv


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters. Defaults are CleanRL's MuJoCo ones with VecNormalize-style scaling.

    Attributes:
        n_envs: parallel env copies; one rollout has ``n_envs * n_steps`` transitions.
        n_steps: steps per env per rollout.
        batch_size: minibatch size (the rollout is cut into ``n_envs * n_steps / batch_size``).
        n_epochs: passes over each rollout.
        learning_rate: Adam step size; ``lr_schedule`` ``"linear"`` anneals it to 0.
        gamma, gae_lambda: discount and GAE parameter.
        clip_range: PPO ratio clip; ``clip_range_vf`` clips value updates when set.
        ent_coef, vf_coef: entropy bonus and value loss weights.
        max_grad_norm: global gradient-norm clip.
        target_kl: stop the epoch loop early when the approximate KL exceeds it.
        normalize_obs, normalize_reward: running normalisation (observations are
            normalised inside the saved policy; rewards by the std of the discounted return).
        clip_obs, clip_reward: clip after normalisation.
        policy: network shape.
        n_workers: env-stepping processes (``None`` = all cores).
        torch_threads: intra-op threads of torch in the training process. 1 by default:
            the networks are small, and idle OpenMP threads spin on the cores the env
            workers need (measured: 2 threads cut reference-preset throughput by a third).
        device: ``"auto"`` (CUDA when present), ``"cpu"`` or ``"cuda"``.
    """

    n_envs: int = 8
    n_steps: int = 256
    batch_size: int = 64
    n_epochs: int = 10
    learning_rate: float = 3e-4
    lr_schedule: str = "linear"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    clip_range_vf: float | None = None
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float | None = None
    normalize_advantage: bool = True
    normalize_obs: bool = True
    normalize_reward: bool = True
    clip_obs: float = 10.0
    clip_reward: float = 10.0
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    n_workers: int | None = None
    torch_threads: int = 1
    device: str = "auto"

    def validate(self) -> None:
        rollout = self.n_envs * self.n_steps
        if min(self.n_envs, self.n_steps, self.batch_size, self.n_epochs) < 1:
            raise InputError("PPO needs n_envs, n_steps, batch_size and n_epochs >= 1")
        if rollout % self.batch_size:
            raise InputError(f"PPO batch_size {self.batch_size} must divide n_envs * n_steps = {rollout}")
        if self.torch_threads < 1:
            raise InputError("torch_threads must be >= 1")
        if self.lr_schedule not in ("constant", "linear"):
            raise InputError(f"unknown lr_schedule {self.lr_schedule!r}: use constant or linear")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"unknown device {self.device!r}: use auto, cpu or cuda")

    def to_dict(self) -> dict[str, Any]:
        return plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PPOConfig":
        data = dict(data)
        policy = {k: tuple(v) if isinstance(v, list) else v for k, v in data.pop("policy", {}).items()}
        return cls(**data, policy=PolicyConfig(**policy))


PRESETS: dict[str, PPOConfig] = {
    # CleanRL's ppo_continuous_action defaults, spread over 8 envs.
    "default": PPOConfig(),
    # The authors' COMPILER code's PPO2 (github caixq1996/COMPILER, its ppo2.py defaults): 32 x 2048 per
    # rollout, 4 minibatches, 4 epochs, constant lr, shared 64-64 tanh trunk, raw inputs.
    "reference": PPOConfig(
        n_envs=32, n_steps=2048, batch_size=16384, n_epochs=4, lr_schedule="constant",
        normalize_obs=False, normalize_reward=False, policy=PolicyConfig(shared_trunk=True),
    ),
    # RL Zoo's tuned PPO for Hopper (hyperparams/ppo.yml): VecNormalize, 256-256 ReLU.
    "rl-zoo-hopper": PPOConfig(
        n_envs=1, n_steps=512, batch_size=32, n_epochs=5, learning_rate=9.80828e-05,
        lr_schedule="constant", gamma=0.999, gae_lambda=0.99, ent_coef=0.00229519,
        vf_coef=0.835671, max_grad_norm=0.7,
        policy=PolicyConfig((256, 256), (256, 256), "relu", False, -2.0, False),
    ),
}


def preset(name: str, **overrides: Any) -> PPOConfig:
    """A named set of PPO settings, with fields overridden."""
    if name not in PRESETS:
        raise InputError(f"unknown PPO preset {name!r}: choose from {', '.join(PRESETS)}")
    return replace(PRESETS[name], **overrides)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("device cuda requested but torch sees no CUDA device")
    return torch.device(name)


@dataclass
class Rollout:
    """One rollout of ``n_steps`` x ``n_envs`` transitions, before any reward shaping.

    ``raw_obs`` and ``actions`` are what a discriminator scores; ``env_rewards`` are the
    env's own (the imitation learners replace them, evaluation keeps them).
    """

    inputs: np.ndarray  # (n_steps, n_envs, obs_dim) float32: normalised policy inputs
    raw_obs: np.ndarray  # (n_steps, n_envs, obs_dim) float64: env observations
    actions: np.ndarray  # (n_steps, n_envs, act_dim) float32: sampled, unclipped
    log_probs: np.ndarray  # (n_steps, n_envs)
    values: np.ndarray  # (n_steps, n_envs)
    env_rewards: np.ndarray  # (n_steps, n_envs)
    dones: np.ndarray  # (n_steps, n_envs): 1 where the episode ended after this step
    bootstrap: np.ndarray  # (n_steps, n_envs): γ·V(final obs) where a time limit cut the episode
    last_value: np.ndarray  # (n_envs,)

    def transitions(self) -> tuple[np.ndarray, np.ndarray]:
        """(observations, actions) as flat (n, dim) arrays, in time-major order."""
        return self.raw_obs.reshape(-1, self.raw_obs.shape[-1]), self.actions.reshape(-1, self.actions.shape[-1])


class PPO:
    """The PPO learner: a policy, its optimiser and normalisers, stepped one rollout at a time.

    :func:`train` runs it on the env's reward; the adversarial imitation loop calls
    :meth:`collect` and :meth:`learn` itself, with rewards of its own in between.
    """

    def __init__(self, info: EnvInfo, config: PPOConfig, total_steps: int, seed: int) -> None:
        config.validate()
        if total_steps < 1:
            raise InputError(f"PPO needs a positive step budget, got {total_steps}")
        self.config, self.info = config, info
        self.device = resolve_device(config.device)
        use_threads(config.torch_threads)
        # Private generators, none global: the initial parameters come from their own one
        # (used only here), the action noise from another, both seeded with ``seed``.
        self.rng = np.random.default_rng(seed)
        self.action_generator = torch.Generator().manual_seed(seed)
        self.n_rollouts = -(-total_steps // (config.n_envs * config.n_steps))
        self.policy = ActorCritic(info.obs_dim, info.act_dim, config.policy, config.clip_obs,
                                  generator=torch.Generator().manual_seed(seed))
        self.policy.to(self.device)
        # fused Adam: one kernel for all parameters, a third faster on small CPU networks
        self.optimiser = torch.optim.Adam(self.policy.parameters(), lr=config.learning_rate, eps=1e-5, fused=True)
        self.policy.to("cpu")
        self.obs_rms = RunningMeanStd(info.obs_dim) if config.normalize_obs else None
        self.return_rms = RunningMeanStd(()) if config.normalize_reward else None
        self.discounted_return = np.zeros(config.n_envs)
        self.episodes: list[tuple[int, float, int]] = []  # (env step at its end, env return, length)
        self.episode_return = np.zeros(config.n_envs)
        self.episode_length = np.zeros(config.n_envs, dtype=int)
        self.steps = 0
        self.rollouts_done = 0
        self.obs: np.ndarray | None = None

    def start(self, envs: VecEnv) -> None:
        """Reset every env (at the start, and when a run resumes) from the learner's rng."""
        self.obs = envs.reset(self.rng.integers(0, 2**31 - 1, self.config.n_envs))
        self.episode_return[:], self.episode_length[:] = 0.0, 0
        self.discounted_return[:] = 0.0

    def _value_of(self, raw_obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.policy(self.policy.normalise(torch.as_tensor(raw_obs)))[1].numpy()

    def collect(self, envs: VecEnv) -> Rollout:
        """Step the envs ``n_steps`` times with the current (stochastic) policy."""
        config, policy = self.config, self.policy
        n_steps, n_envs = config.n_steps, config.n_envs
        if config.lr_schedule == "linear":
            for group in self.optimiser.param_groups:
                group["lr"] = config.learning_rate * (1.0 - self.rollouts_done / self.n_rollouts)
        policy.set_normaliser(self.obs_rms)  # frozen for the rollout, so stored inputs stay valid
        shape = (n_steps, n_envs)
        r = Rollout(np.zeros((*shape, self.info.obs_dim), np.float32), np.zeros((*shape, self.info.obs_dim)),
                    np.zeros((*shape, self.info.act_dim), np.float32), np.zeros(shape, np.float32), np.zeros(shape),
                    np.zeros(shape), np.zeros(shape), np.zeros(shape), np.zeros(n_envs))
        obs = self.obs
        for t in range(n_steps):
            with torch.no_grad():
                x = policy.normalise(torch.as_tensor(obs))
                mean, value = policy(x)
                action = mean + torch.randn(mean.shape, generator=self.action_generator) * policy.log_std.exp()
                logp = policy.log_prob(mean, action)
            r.inputs[t], r.actions[t], r.log_probs[t], r.values[t] = x.numpy(), action.numpy(), logp.numpy(), value.numpy()
            r.raw_obs[t] = obs
            result = envs.step(action.numpy().astype(np.float64))
            self.episode_return += result.rewards
            self.episode_length += 1
            self.steps += n_envs
            if result.truncated.any():  # bootstrap: a time limit is not a terminal state
                ends = np.flatnonzero(result.truncated & ~result.terminated)
                if len(ends):
                    r.bootstrap[t, ends] = config.gamma * self._value_of(result.final_obs[ends])
            r.env_rewards[t], r.dones[t] = result.rewards, result.done
            for i in np.flatnonzero(result.done):
                self.episodes.append((self.steps, float(self.episode_return[i]), int(self.episode_length[i])))
            self.episode_return[result.done], self.episode_length[result.done] = 0.0, 0
            obs = result.obs
        self.obs = obs
        r.last_value = self._value_of(obs)
        if self.obs_rms is not None:
            self.obs_rms.update(r.raw_obs.reshape(-1, self.info.obs_dim))
        return r

    def learn(self, rollout: Rollout, rewards: np.ndarray | None = None) -> dict[str, float]:
        """One PPO update on ``rollout``, with ``rewards`` (n_steps, n_envs) or the env's own."""
        config, n_steps = self.config, self.config.n_steps
        rewards = np.array(rollout.env_rewards if rewards is None else rewards, dtype=np.float64)
        if self.return_rms is not None:  # scale by the std of the discounted return (VecNormalize)
            for t in range(n_steps):
                self.discounted_return = self.discounted_return * config.gamma + rewards[t]
                self.return_rms.update(self.discounted_return)
                rewards[t] = np.clip(rewards[t] / np.sqrt(self.return_rms.var + 1e-8), -config.clip_reward, config.clip_reward)
                self.discounted_return[rollout.dones[t] > 0] = 0.0
        rewards += rollout.bootstrap

        # -- GAE(λ) -----------------------------------------------------------------------
        advantages = np.zeros_like(rewards)
        last_gae = np.zeros(config.n_envs)
        next_value = rollout.last_value
        for t in reversed(range(n_steps)):
            nonterminal = 1.0 - rollout.dones[t]
            delta = rewards[t] + config.gamma * next_value * nonterminal - rollout.values[t]
            last_gae = delta + config.gamma * config.gae_lambda * nonterminal * last_gae
            advantages[t] = last_gae
            next_value = rollout.values[t]
        returns = advantages + rollout.values

        # -- clipped-surrogate update -------------------------------------------------------
        size, device = n_steps * config.n_envs, self.device
        rows = lambda x: torch.as_tensor(x.reshape(size, -1), device=device)  # noqa: E731
        flat = lambda x: torch.as_tensor(x.reshape(size), dtype=torch.float32, device=device)  # noqa: E731
        self.policy.to(device)
        stats = _update(self.policy, self.optimiser, config, rows(rollout.inputs), rows(rollout.actions),
                        flat(rollout.log_probs), flat(advantages), flat(returns), flat(rollout.values), self.rng)
        self.policy.to("cpu")
        self.rollouts_done += 1
        self.policy.set_normaliser(self.obs_rms)
        return stats

    @property
    def finished(self) -> bool:
        return self.rollouts_done >= self.n_rollouts

    def recent_return(self, window: int = 20) -> float:
        recent = [r for _, r, _ in self.episodes[-window:]]
        return float(np.mean(recent)) if recent else float("nan")

    # -- resuming ----------------------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        """Everything :meth:`load_state` needs to continue, as torch-saveable plain types.

        The learner's randomness is its own: the numpy ``rng`` (minibatch order, env reset
        seeds) and the action-noise generator; training draws nothing from torch's global
        generator, so its state is not saved.
        """
        self.policy.set_normaliser(self.obs_rms)
        return {
            "policy": self.policy.checkpoint(), "optimiser": self.optimiser.state_dict(),
            "obs_rms": self.obs_rms.state() if self.obs_rms else None,
            "return_rms": {"mean": float(self.return_rms.mean), "var": float(self.return_rms.var),
                           "count": float(self.return_rms.count)} if self.return_rms else None,
            "rng": self.rng.bit_generator.state, "action_generator": self.action_generator.get_state(),
            "episodes": self.episodes, "steps": self.steps,
            "rollouts_done": self.rollouts_done,
        }

    def load_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state`'s dict.

        States saved before the learner stopped seeding torch's global generator also hold
        a ``torch_rng``; it is ignored, since nothing the learner does draws from it.
        """
        self.policy.load_state_dict(state["policy"]["state_dict"])
        self.policy.normalise_obs = state["policy"]["normalise_obs"]
        self.optimiser.load_state_dict(state["optimiser"])
        if self.obs_rms is not None:
            self.obs_rms = RunningMeanStd.from_state(state["obs_rms"])
        if self.return_rms is not None:
            self.return_rms.mean = np.asarray(state["return_rms"]["mean"])
            self.return_rms.var = np.asarray(state["return_rms"]["var"])
            self.return_rms.count = state["return_rms"]["count"]
        self.rng.bit_generator.state = state["rng"]
        self.action_generator.set_state(state["action_generator"])
        self.episodes = [tuple(e) for e in state["episodes"]]
        self.steps, self.rollouts_done = state["steps"], state["rollouts_done"]


def train(
    spec: EnvSpec,
    config: PPOConfig,
    total_steps: int,
    seed: int,
    progress: ProgressFn | None = None,
    checkpoint_every: int | None = None,
    on_checkpoint: CheckpointFn | None = None,
) -> TrainResult:
    """Train a PPO agent on the env's own reward for at least ``total_steps`` env steps.

    ``on_checkpoint(step, policy)`` is called at step 0 and then every
    ``checkpoint_every`` steps (at the first rollout boundary past each multiple) and at the end,
    with the live policy: copy what you need.
    """
    learner = PPO(spec.describe(), config, total_steps, seed)
    next_checkpoint, start = 0, time.perf_counter()
    with VecEnv(spec, config.n_envs, config.n_workers) as envs:
        learner.start(envs)
        while not learner.finished:
            if on_checkpoint and checkpoint_every and learner.steps >= next_checkpoint:
                learner.policy.set_normaliser(learner.obs_rms)
                on_checkpoint(learner.steps, learner.policy)
                next_checkpoint = learner.steps + checkpoint_every
            stats = learner.learn(learner.collect(envs))
            if progress:
                progress(learner.steps, {"return": learner.recent_return(),
                                         "steps_per_s": learner.steps / (time.perf_counter() - start), **stats})
    if on_checkpoint:
        on_checkpoint(learner.steps, learner.policy)
    return TrainResult(learner.policy, learner.episodes, learner.steps, time.perf_counter() - start)


def _update(policy: ActorCritic, optimiser, config: PPOConfig, b_obs, b_act, b_logp, b_adv, b_ret, b_val, rng) -> dict[str, float]:
    size = b_obs.shape[0]
    params = list(policy.parameters())
    stats: dict[str, float] = {}
    for _ in range(config.n_epochs):
        # One gather per epoch, then contiguous slices: per-minibatch fancy indexing of six
        # tensors costs more than the network on 64-sample minibatches.
        order = torch.as_tensor(rng.permutation(size), device=b_obs.device)
        obs, act, old_logp, adv_all, ret, old_val = (x[order] for x in (b_obs, b_act, b_logp, b_adv, b_ret, b_val))
        for begin in range(0, size, config.batch_size):
            batch = slice(begin, begin + config.batch_size)
            mean, value = policy(obs[batch])
            log_ratio = policy.log_prob(mean, act[batch]) - old_logp[batch]
            ratio = log_ratio.exp()
            adv = adv_all[batch]
            if config.normalize_advantage and adv.shape[0] > 1:
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            # L^CLIP (Schulman et al. 2017, eq. 7), as a loss to minimise
            policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - config.clip_range, 1 + config.clip_range)).mean()
            if config.clip_range_vf is None:
                value_loss = 0.5 * (value - ret[batch]).pow(2).mean()
            else:
                clipped = old_val[batch] + (value - old_val[batch]).clamp(-config.clip_range_vf, config.clip_range_vf)
                value_loss = 0.5 * torch.max((value - ret[batch]).pow(2), (clipped - ret[batch]).pow(2)).mean()
            entropy = policy.entropy()
            loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(params, config.max_grad_norm, foreach=True)
            optimiser.step()
        with torch.no_grad():  # diagnostics of the epoch's last minibatch (as SB3 logs them)
            stats = {"approx_kl": float(((ratio - 1) - log_ratio).mean()),
                     "clip_fraction": float(((ratio - 1).abs() > config.clip_range).float().mean()),
                     "value_loss": float(value_loss), "entropy": float(entropy)}
        if config.target_kl is not None and stats["approx_kl"] > config.target_kl:
            break
    return stats
