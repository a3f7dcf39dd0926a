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
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from vpil_data.artifacts.hashing import plain
from vpil_data.envs.spec import EnvSpec
from vpil_data.errors import InputError
from vpil_data.rl.policy import ActorCritic, PolicyConfig, RunningMeanStd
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
    # The reference COMPILER's PPO2 (notes/reference-implementation.md): 32 x 2048 per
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


@dataclass
class TrainResult:
    policy: ActorCritic
    episodes: list[tuple[int, float, int]]  # (env step at the episode's end, return, length)
    env_steps: int
    wall_time_s: float

    @property
    def steps_per_second(self) -> float:
        return self.env_steps / self.wall_time_s


ProgressFn = Callable[[int, dict[str, float]], None]
CheckpointFn = Callable[[int, ActorCritic], None]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("device cuda requested but torch sees no CUDA device")
    return torch.device(name)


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
    config.validate()
    if total_steps < 1:
        raise InputError(f"PPO needs a positive step budget, got {total_steps}")
    device = resolve_device(config.device)
    torch.manual_seed(seed)
    torch.set_num_threads(config.torch_threads)
    rng = np.random.default_rng(seed)
    action_generator = torch.Generator().manual_seed(seed)

    info = spec.describe()
    n_envs, n_steps = config.n_envs, config.n_steps
    rollout_size = n_envs * n_steps
    n_rollouts = -(-total_steps // rollout_size)
    policy = ActorCritic(info.obs_dim, info.act_dim, config.policy, config.clip_obs)
    policy.to(device)
    # fused Adam: one kernel for all parameters, a third faster on small CPU networks
    optimiser = torch.optim.Adam(policy.parameters(), lr=config.learning_rate, eps=1e-5, fused=True)
    policy.to("cpu")
    obs_rms = RunningMeanStd(info.obs_dim) if config.normalize_obs else None
    return_rms = RunningMeanStd(()) if config.normalize_reward else None
    discounted_return = np.zeros(n_envs)

    obs_buf = np.zeros((n_steps, n_envs, info.obs_dim), dtype=np.float32)
    act_buf = np.zeros((n_steps, n_envs, info.act_dim), dtype=np.float32)
    logp_buf = np.zeros((n_steps, n_envs), dtype=np.float32)
    rew_buf = np.zeros((n_steps, n_envs))
    done_buf = np.zeros((n_steps, n_envs))  # 1 where the episode ended after this step
    val_buf = np.zeros((n_steps, n_envs))

    episodes: list[tuple[int, float, int]] = []
    episode_return, episode_length = np.zeros(n_envs), np.zeros(n_envs, dtype=int)
    steps, next_checkpoint = 0, 0
    start = time.perf_counter()

    def evaluate_inputs(x: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        return policy(policy.normalise(torch.as_tensor(x)))

    with VecEnv(spec, n_envs, config.n_workers) as envs:
        obs = envs.reset(rng.integers(0, 2**31 - 1, n_envs))
        for rollout in range(n_rollouts):
            if on_checkpoint and checkpoint_every and steps >= next_checkpoint:
                policy.set_normaliser(obs_rms)
                on_checkpoint(steps, policy)
                next_checkpoint = steps + checkpoint_every
            if config.lr_schedule == "linear":
                for group in optimiser.param_groups:
                    group["lr"] = config.learning_rate * (1.0 - rollout / n_rollouts)
            policy.set_normaliser(obs_rms)  # frozen for the rollout, so stored inputs stay valid
            raw_obs = []
            # -- rollout ----------------------------------------------------------------
            for t in range(n_steps):
                with torch.no_grad():
                    x = policy.normalise(torch.as_tensor(obs))
                    mean, value = policy(x)
                    action = mean + torch.randn(mean.shape, generator=action_generator) * policy.log_std.exp()
                    logp = policy.log_prob(mean, action)
                obs_buf[t], act_buf[t], logp_buf[t], val_buf[t] = x.numpy(), action.numpy(), logp.numpy(), value.numpy()
                result = envs.step(action.numpy().astype(np.float64))
                raw_obs.append(obs)
                reward = result.rewards
                episode_return += reward
                episode_length += 1
                steps += n_envs
                if return_rms is not None:
                    discounted_return = discounted_return * config.gamma + reward
                    return_rms.update(discounted_return)
                    reward = np.clip(reward / np.sqrt(return_rms.var + 1e-8), -config.clip_reward, config.clip_reward)
                    discounted_return[result.done] = 0.0
                if result.truncated.any():  # bootstrap: a time limit is not a terminal state
                    ends = np.flatnonzero(result.truncated & ~result.terminated)
                    if len(ends):
                        with torch.no_grad():
                            _, final_value = evaluate_inputs(result.final_obs[ends])
                        reward = reward.copy()
                        reward[ends] += config.gamma * final_value.numpy()
                rew_buf[t], done_buf[t] = reward, result.done
                for i in np.flatnonzero(result.done):
                    episodes.append((steps, float(episode_return[i]), int(episode_length[i])))
                episode_return[result.done], episode_length[result.done] = 0.0, 0
                obs = result.obs
            with torch.no_grad():
                _, last_value = evaluate_inputs(obs)
            if obs_rms is not None:
                obs_rms.update(np.concatenate(raw_obs))

            # -- GAE(λ) -------------------------------------------------------------------
            advantages = np.zeros_like(rew_buf)
            last_gae = np.zeros(n_envs)
            next_value = last_value.numpy()
            for t in reversed(range(n_steps)):
                nonterminal = 1.0 - done_buf[t]
                delta = rew_buf[t] + config.gamma * next_value * nonterminal - val_buf[t]
                last_gae = delta + config.gamma * config.gae_lambda * nonterminal * last_gae
                advantages[t] = last_gae
                next_value = val_buf[t]
            returns = advantages + val_buf

            # -- clipped-surrogate update -----------------------------------------------------
            b_obs = torch.as_tensor(obs_buf.reshape(rollout_size, -1), device=device)
            b_act = torch.as_tensor(act_buf.reshape(rollout_size, -1), device=device)
            b_logp = torch.as_tensor(logp_buf.reshape(-1), device=device)
            b_adv = torch.as_tensor(advantages.reshape(-1), dtype=torch.float32, device=device)
            b_ret = torch.as_tensor(returns.reshape(-1), dtype=torch.float32, device=device)
            b_val = torch.as_tensor(val_buf.reshape(-1), dtype=torch.float32, device=device)
            policy.to(device)
            stats = _update(policy, optimiser, config, b_obs, b_act, b_logp, b_adv, b_ret, b_val, rng)
            policy.to("cpu")
            if progress:
                recent = [r for _, r, _ in episodes[-20:]]
                elapsed = time.perf_counter() - start
                progress(steps, {"return": float(np.mean(recent)) if recent else float("nan"),
                                 "steps_per_s": steps / elapsed, **stats})
    policy.set_normaliser(obs_rms)
    if on_checkpoint:
        on_checkpoint(steps, policy)
    return TrainResult(policy, episodes, steps, time.perf_counter() - start)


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
