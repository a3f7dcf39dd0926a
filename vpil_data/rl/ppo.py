"""Proximal Policy Optimisation for continuous control, in one file (CleanRL style).

Schulman et al. 2017, with the details that matter in practice (Huang et al. 2022, "The
37 implementation details of PPO"): GAE, per-minibatch advantage normalisation, clipped
surrogate, optional value clipping, gradient-norm clipping, running observation and
return normalisation as SB3's VecNormalize does it, and value bootstrapping at time-limit
truncations.

The settings (:class:`PPOConfig`) express both the RL Zoo's tuned hyperparameters and the
reference COMPILER's big-batch PPO2 ones; see :func:`preset`.

Every learner here trains K seeds at once (solo is K = 1, the same code): the seeds'
networks are stacked and updated by the same ops, and seed k's results do not depend on
the seeds beside it (:class:`PPO`, :func:`train_seeds`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace
from typing import Any, Sequence

import numpy as np
import torch

from vpil_data.artifacts.hashing import plain
from vpil_data.configs import check_types
from vpil_data.envs.spec import EnvInfo, EnvSpec
from vpil_data.errors import InputError
from vpil_data.nn import Adam, finite_members, member_optimiser_state, stack_optimiser_states, use_threads
from vpil_data.rl.policy import ActorCritic, PolicyConfig, RunningMeanStd, StackedActorCritic
from vpil_data.rl.training import CheckpointFn, ProgressFn, SeedCheckpointFn, TrainResult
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
        check_types(self, "ppo.")
        rollout = self.n_envs * self.n_steps
        if min(self.n_envs, self.n_steps, self.batch_size, self.n_epochs) < 1:
            raise InputError("PPO needs n_envs, n_steps, batch_size and n_epochs >= 1")
        if self.n_envs > MAX_ENVS:
            raise InputError(f"ppo.n_envs {self.n_envs}: at most {MAX_ENVS} envs per learner")
        positive = {"learning_rate": self.learning_rate, "clip_range": self.clip_range, "max_grad_norm": self.max_grad_norm,
                    "clip_obs": self.clip_obs, "clip_reward": self.clip_reward, "clip_range_vf": self.clip_range_vf,
                    "target_kl": self.target_kl}
        for name, value in positive.items():
            if value is not None and not value > 0:
                raise InputError(f"ppo.{name} must be positive, got {value}")
        for name, value in {"ent_coef": self.ent_coef, "vf_coef": self.vf_coef}.items():
            if value < 0:
                raise InputError(f"ppo.{name} must not be negative, got {value}")
        for name, value in {"gamma": self.gamma, "gae_lambda": self.gae_lambda}.items():
            if not 0 <= value <= 1:
                raise InputError(f"ppo.{name} must lie in [0, 1], got {value}")
        self.policy.validate()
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


MAX_ENVS = 1024
"""Envs one learner steps at most (each is a MuJoCo model in a worker process)."""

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
    """One rollout of ``n_steps`` x ``n_envs`` transitions per seed, before any reward shaping.

    Arrays are (n_steps, K, n_envs, ...): step, seed, env. ``raw_obs`` and ``actions`` are
    what a discriminator scores; ``env_rewards`` are the env's own (the imitation learners
    replace them, evaluation keeps them).
    """

    inputs: np.ndarray  # (n_steps, K, n_envs, obs_dim) float32: normalised policy inputs
    raw_obs: np.ndarray  # (n_steps, K, n_envs, obs_dim) float64: env observations
    actions: np.ndarray  # (n_steps, K, n_envs, act_dim) float32: sampled, unclipped
    log_probs: np.ndarray  # (n_steps, K, n_envs)
    values: np.ndarray  # (n_steps, K, n_envs)
    env_rewards: np.ndarray  # (n_steps, K, n_envs)
    dones: np.ndarray  # (n_steps, K, n_envs): 1 where the episode ended after this step
    bootstrap: np.ndarray  # (n_steps, K, n_envs): γ·V(final obs) where a time limit cut the episode
    last_value: np.ndarray  # (K, n_envs)

    def transitions(self) -> tuple[np.ndarray, np.ndarray]:
        """(observations, actions) as (K, n_steps * n_envs, dim) arrays, each seed's in time-major order."""
        return _per_seed(self.raw_obs), _per_seed(self.actions)

    def of_members(self, members: Sequence[int]) -> "Rollout":
        """The rollout of some members only (index ``members`` of the K), as their own learner would have it."""
        index = np.asarray(members)
        return Rollout(*(getattr(self, f.name)[index] if f.name == "last_value" else getattr(self, f.name)[:, index]
                         for f in fields(self)))


def _per_seed(x: np.ndarray) -> np.ndarray:
    """(n_steps, K, n_envs, ...) -> (K, n_steps * n_envs, ...), time-major within each seed."""
    x = np.swapaxes(x, 0, 1)
    return x.reshape(x.shape[0], x.shape[1] * x.shape[2], *x.shape[3:])


class PPO:
    """K independent PPO learners, one per seed, stepped and updated together.

    Solo training is K = 1. Each seed has its own random streams (numpy ``rngs[k]`` for env
    reset seeds and minibatch order, ``action_generators[k]`` for action noise), its own
    normalisers, episodes and optimiser moments; the networks of all seeds are one
    :class:`StackedActorCritic`, so a minibatch step of K seeds costs about one of a single
    seed. Seed k's results do not depend on which other seeds train beside it (tested bit
    for bit). The envs are one :class:`VecEnv` of ``K * n_envs``: seed k owns envs
    ``k * n_envs`` to ``(k + 1) * n_envs - 1``.

    A seed whose parameters stop being finite is *diverged*: it is recorded in
    :attr:`diverged`, its envs stop stepping, and the others carry on (every op acts on a
    seed's own slice, so a NaN stays in it).

    :func:`train` runs it on the env's reward; the adversarial imitation loop calls
    :meth:`collect` and :meth:`learn` itself, with rewards of its own in between.
    """

    def __init__(self, info: EnvInfo, config: PPOConfig, total_steps: int, seeds: int | Sequence[int]) -> None:
        config.validate()
        if total_steps < 1:
            raise InputError(f"PPO needs a positive step budget, got {total_steps}")
        self.seeds = [int(seeds)] if isinstance(seeds, (int, np.integer)) else [int(s) for s in seeds]
        if not self.seeds:
            raise InputError("PPO needs at least one seed")
        if len(self.seeds) > 1 and config.target_kl is not None:
            raise InputError("target_kl stops each seed's epochs at its own point; train such seeds one at a time")
        self.config, self.info = config, info
        self.device = resolve_device(config.device)
        use_threads(config.torch_threads)
        k, n = len(self.seeds), config.n_envs
        # Private generators per seed, none global: the initial parameters come from their own
        # one (used only here), the action noise from another, both seeded with the seed.
        self.rngs = [np.random.default_rng(seed) for seed in self.seeds]
        self.action_generators = [torch.Generator().manual_seed(seed) for seed in self.seeds]
        self.n_rollouts = -(-total_steps // (config.n_envs * config.n_steps))
        self.policy = StackedActorCritic([ActorCritic(info.obs_dim, info.act_dim, config.policy, config.clip_obs,
                                                      generator=torch.Generator().manual_seed(seed))
                                          for seed in self.seeds])
        self.policy.to(self.device)
        # each seed's gradient clipped to its own norm, its moments its own (vpil_data.nn.Adam)
        self.optimiser = Adam(self.policy.parameters(), lr=config.learning_rate, eps=1e-5,
                              max_grad_norm=config.max_grad_norm)
        self.policy.to("cpu")
        self.obs_rms = [RunningMeanStd(info.obs_dim) for _ in self.seeds] if config.normalize_obs else None
        self.return_rms = [RunningMeanStd(()) for _ in self.seeds] if config.normalize_reward else None
        self.discounted_return = np.zeros((k, n))
        self.episodes: list[list[tuple[int, float, int]]] = [[] for _ in self.seeds]  # (env step at end, return, length)
        self.episode_return = np.zeros((k, n))
        self.episode_length = np.zeros((k, n), dtype=int)
        self.steps = 0  # env steps of each seed
        self.rollouts_done = 0
        self.diverged: dict[int, str] = {}  # seed index -> what went wrong
        self.obs: np.ndarray | None = None  # (K, n_envs, obs_dim)

    @property
    def n_seeds(self) -> int:
        return len(self.seeds)

    @property
    def alive(self) -> np.ndarray:
        """(K,) bool: the seeds still training."""
        return np.array([k not in self.diverged for k in range(self.n_seeds)])

    def start(self, envs: VecEnv) -> None:
        """Reset every env (at the start, and when a run resumes) from each seed's rng."""
        n = self.config.n_envs
        if envs.n_envs != self.n_seeds * n:
            raise ValueError(f"PPO of {self.n_seeds} seeds x {n} envs needs {self.n_seeds * n} envs, got {envs.n_envs}")
        seeds = np.concatenate([rng.integers(0, 2**31 - 1, n) for rng in self.rngs])
        self.obs = envs.reset(seeds).reshape(self.n_seeds, n, -1)
        self.episode_return[:], self.episode_length[:] = 0.0, 0
        self.discounted_return[:] = 0.0

    def _sync_normalisers(self) -> None:
        for k in range(self.n_seeds):
            self.policy.set_normaliser(k, self.obs_rms[k] if self.obs_rms else None)

    def _values_of(self, raw_obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.policy(self.policy.normalise(torch.as_tensor(raw_obs)))[1].numpy()

    def collect(self, envs: VecEnv) -> Rollout:
        """Step the envs ``n_steps`` times with the current (stochastic) policies."""
        config, policy, info = self.config, self.policy, self.info
        n_steps, n_envs, k = config.n_steps, config.n_envs, self.n_seeds
        if config.lr_schedule == "linear":
            for group in self.optimiser.param_groups:
                group["lr"] = config.learning_rate * (1.0 - self.rollouts_done / self.n_rollouts)
        self._sync_normalisers()  # frozen for the rollout, so stored inputs stay valid
        shape = (n_steps, k, n_envs)
        r = Rollout(np.zeros((*shape, info.obs_dim), np.float32), np.zeros((*shape, info.obs_dim)),
                    np.zeros((*shape, info.act_dim), np.float32), np.zeros(shape, np.float32), np.zeros(shape),
                    np.zeros(shape), np.zeros(shape), np.zeros(shape), np.zeros((k, n_envs)))
        live = np.repeat(self.alive, n_envs)
        obs = self.obs
        for t in range(n_steps):
            with torch.no_grad():
                x = policy.normalise(torch.as_tensor(obs))
                mean, value = policy(x)
                noise = torch.stack([torch.randn(mean.shape[1:], generator=g) for g in self.action_generators])
                action = mean + noise * policy.log_std.exp()[:, None]
                logp = policy.log_prob(mean, action)
            r.inputs[t], r.actions[t], r.log_probs[t], r.values[t] = x.numpy(), action.numpy(), logp.numpy(), value.numpy()
            r.raw_obs[t] = obs
            result = envs.step(action.numpy().reshape(k * n_envs, -1).astype(np.float64), active=live)
            rewards, done = result.rewards.reshape(k, n_envs), result.done.reshape(k, n_envs)
            self.episode_return += rewards
            self.episode_length += 1
            self.steps += n_envs
            cut = (result.truncated & ~result.terminated).reshape(k, n_envs)
            if cut.any():  # bootstrap: a time limit is not a terminal state
                final = np.where(cut[..., None], result.final_obs.reshape(k, n_envs, -1), 0.0)
                r.bootstrap[t] = np.where(cut, config.gamma * self._values_of(final), 0.0)
            r.env_rewards[t], r.dones[t] = rewards, done
            for s, i in zip(*np.nonzero(done)):
                self.episodes[s].append((self.steps, float(self.episode_return[s, i]), int(self.episode_length[s, i])))
            self.episode_return[done], self.episode_length[done] = 0.0, 0
            obs = result.obs.reshape(k, n_envs, -1)
        self.obs = obs
        r.last_value = self._values_of(obs)
        if self.obs_rms is not None:
            for s, rms in enumerate(self.obs_rms):
                rms.update(r.raw_obs[:, s].reshape(-1, info.obs_dim))
        return r

    @torch.no_grad()
    def log_probability(self, observations: torch.Tensor, actions: torch.Tensor, clipped: bool = False
                        ) -> torch.Tensor:
        """(K, n) log π_k(a|s) of each seed's current policy, on its (K, n, obs_dim) raw
        observations, normalised as the last rollout's were (AIRL's discriminator needs it).
        ``clipped``: of the action as the env ran it, clipped to the action bounds
        (:meth:`~vpil_data.rl.policy.StackedActorCritic.clipped_log_prob`)."""
        mean, _ = self.policy(self.policy.normalise(observations))
        if clipped:
            return self.policy.clipped_log_prob(mean, actions, self.info.action_low, self.info.action_high)
        return self.policy.log_prob(mean, actions)

    def of_members(self, members: Sequence[int]) -> "Members":
        """Members ``members`` of this learner as one reward source sees them (a row's part)."""
        return Members(self, members)

    def learn(self, rollout: Rollout, rewards: np.ndarray | None = None) -> list[dict[str, float]]:
        """One PPO update of every seed on ``rollout``, with ``rewards`` (n_steps, K, n_envs)
        or the env's own; returns each seed's diagnostics."""
        config, n_steps = self.config, self.config.n_steps
        rewards = np.array(rollout.env_rewards if rewards is None else rewards, dtype=np.float64)
        if self.return_rms is not None:  # scale by the std of the discounted return (VecNormalize)
            self._scale_rewards(rewards, rollout.dones)
        rewards += rollout.bootstrap

        # -- GAE(λ), every env of every seed at once --------------------------------------
        advantages = np.zeros_like(rewards)
        last_gae = np.zeros(rewards.shape[1:])
        next_value = rollout.last_value
        for t in reversed(range(n_steps)):
            nonterminal = 1.0 - rollout.dones[t]
            delta = rewards[t] + config.gamma * next_value * nonterminal - rollout.values[t]
            last_gae = delta + config.gamma * config.gae_lambda * nonterminal * last_gae
            advantages[t] = last_gae
            next_value = rollout.values[t]
        returns = advantages + rollout.values

        # -- clipped-surrogate update -------------------------------------------------------
        device = self.device
        rows = lambda x: torch.as_tensor(_per_seed(x), device=device)  # noqa: E731
        flat = lambda x: torch.as_tensor(_per_seed(x), dtype=torch.float32, device=device)  # noqa: E731
        self.policy.to(device)
        stats = _update(self.policy, self.optimiser, config, rows(rollout.inputs), rows(rollout.actions),
                        flat(rollout.log_probs), flat(advantages), flat(returns), flat(rollout.values), self.rngs)
        self.policy.to("cpu")
        self.rollouts_done += 1
        finite = finite_members(self.policy).numpy()
        for s in np.flatnonzero(~finite):
            self.diverged.setdefault(int(s), f"parameters not finite after PPO update {self.rollouts_done}")
        self._sync_normalisers()
        return stats

    def _scale_rewards(self, rewards: np.ndarray, dones: np.ndarray) -> None:
        """Divide (n_steps, K, n_envs) ``rewards`` in place by each member's running std of the
        discounted return, then clip: :class:`RunningMeanStd`'s update (Chan et al.) of every
        member at once, each member's numbers those of its own update."""
        config, members = self.config, self.return_rms
        mean, var = np.array([r.mean for r in members], dtype=np.float64), np.array([r.var for r in members], dtype=np.float64)
        count = np.array([r.count for r in members], dtype=np.float64)
        discounted, batch = self.discounted_return, rewards.shape[2]
        for t in range(rewards.shape[0]):
            discounted = discounted * config.gamma + rewards[t]
            delta = discounted.mean(1) - mean
            total = count + batch
            mean = mean + delta * batch / total
            var = (var * count + discounted.var(1) * batch + delta**2 * count * batch / total) / total
            count = total
            rewards[t] = np.clip(rewards[t] / np.sqrt(var + 1e-8)[:, None], -config.clip_reward, config.clip_reward)
            discounted[dones[t] > 0] = 0.0
        self.discounted_return = discounted
        for k, rms in enumerate(members):
            rms.mean, rms.var, rms.count = mean[k], var[k], float(count[k])

    @property
    def finished(self) -> bool:
        return self.rollouts_done >= self.n_rollouts

    def recent_return(self, k: int = 0, window: int = 20) -> float:
        recent = [r for _, r, _ in self.episodes[k][-window:]]
        return float(np.mean(recent)) if recent else float("nan")

    def member(self, k: int) -> ActorCritic:
        """Seed ``k``'s current policy, stand-alone, with its normaliser."""
        self._sync_normalisers()
        return self.policy.member(k)

    # -- resuming ----------------------------------------------------------------------------

    def state(self, k: int = 0) -> dict[str, Any]:
        """Everything :meth:`load_state` needs to continue seed ``k``, as torch-saveable plain
        types; the same dict a solo learner of that seed saves.

        The learner's randomness is its own: the numpy ``rng`` (minibatch order, env reset
        seeds) and the action-noise generator; training draws nothing from torch's global
        generator, so its state is not saved.
        """
        return {
            "policy": self.member(k).checkpoint(),
            "optimiser": member_optimiser_state(self.optimiser, k),
            "obs_rms": self.obs_rms[k].state() if self.obs_rms else None,
            "return_rms": {"mean": float(self.return_rms[k].mean), "var": float(self.return_rms[k].var),
                           "count": float(self.return_rms[k].count)} if self.return_rms else None,
            "rng": self.rngs[k].bit_generator.state, "action_generator": self.action_generators[k].get_state(),
            "episodes": self.episodes[k], "steps": self.steps,
            "rollouts_done": self.rollouts_done,
        }

    def load_state(self, states: dict[str, Any] | Sequence[dict[str, Any]]) -> None:
        """Continue from :meth:`state`'s dicts, one per seed (a single dict for one seed).

        Every seed must be at the same step (they train in lockstep). States saved before
        the learner stopped seeding torch's global generator also hold a ``torch_rng``; it
        is ignored, since nothing the learner does draws from it.
        """
        states = [states] if isinstance(states, dict) else list(states)
        if len(states) != self.n_seeds:
            raise InputError(f"{len(states)} learner states for {self.n_seeds} seeds")
        if len({(s["steps"], s["rollouts_done"]) for s in states}) != 1:
            raise InputError("the seeds' checkpoints are at different steps: resume them one at a time")
        for k, state in enumerate(states):
            self.policy.load_member(k, state["policy"])
            if self.obs_rms is not None:
                self.obs_rms[k] = RunningMeanStd.from_state(state["obs_rms"])
            if self.return_rms is not None:
                rms = self.return_rms[k]
                rms.mean, rms.var = np.asarray(state["return_rms"]["mean"]), np.asarray(state["return_rms"]["var"])
                rms.count = state["return_rms"]["count"]
            self.rngs[k].bit_generator.state = state["rng"]
            self.action_generators[k].set_state(state["action_generator"])
            self.episodes[k] = [tuple(e) for e in state["episodes"]]
        self.optimiser.load_state_dict(stack_optimiser_states([s["optimiser"] for s in states]))
        self.steps, self.rollouts_done = states[0]["steps"], states[0]["rollouts_done"]
        self._sync_normalisers()


class Members:
    """Some members of a :class:`PPO` learner, with the attributes a reward source reads of
    its learner (``seeds``, ``info``, ``obs``, :meth:`log_probability`), as if they were
    all of it: how each part of a row (members of one method and annotation) sees the
    row's learner. Its results for a member are those of the member's own learner."""

    def __init__(self, learner: PPO, members: Sequence[int]) -> None:
        self.learner, self.index = learner, [int(k) for k in members]
        self.seeds = [learner.seeds[k] for k in self.index]
        self.info = learner.info

    @property
    def n_seeds(self) -> int:
        return len(self.index)

    @property
    def obs(self) -> np.ndarray | None:
        return None if self.learner.obs is None else self.learner.obs[self.index]

    def log_probability(self, observations: torch.Tensor, actions: torch.Tensor, clipped: bool = False) -> torch.Tensor:
        """:meth:`PPO.log_probability` of these members: the others' rows are zeros, and every
        stacked op acts on each member's slice alone, so what comes out is theirs."""
        if self.index == list(range(self.learner.n_seeds)):
            return self.learner.log_probability(observations, actions, clipped)
        padded = [torch.zeros((self.learner.n_seeds, *x.shape[1:]), dtype=x.dtype) for x in (observations, actions)]
        for padding, x in zip(padded, (observations, actions)):
            padding[self.index] = x
        return self.learner.log_probability(*padded, clipped)[self.index]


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
    with a copy of the policy.
    """
    result, = train_seeds(spec, config, total_steps, [seed], progress, checkpoint_every,
                          on_checkpoint and (lambda k, step, policy: on_checkpoint(step, policy)))
    if isinstance(result, str):
        raise RuntimeError(f"PPO diverged: {result}")
    return result


def train_seeds(
    spec: EnvSpec,
    config: PPOConfig,
    total_steps: int,
    seeds: Sequence[int],
    progress: ProgressFn | None = None,
    checkpoint_every: int | None = None,
    on_checkpoint: SeedCheckpointFn | None = None,
) -> list[TrainResult | str]:
    """:func:`train` of every seed at once (one stacked learner); each seed's run is the one
    :func:`train` makes of it. ``on_checkpoint(k, step, policy)`` for seed index ``k``. A
    seed that diverges stops alone; its entry is the reason instead of a result."""
    learner = PPO(spec.describe(), config, total_steps, seeds)
    next_checkpoint, start = 0, time.perf_counter()
    with VecEnv(spec, learner.n_seeds * config.n_envs, config.n_workers) as envs:
        learner.start(envs)
        while not learner.finished and learner.alive.any():
            if on_checkpoint and checkpoint_every and learner.steps >= next_checkpoint:
                for k in np.flatnonzero(learner.alive):
                    on_checkpoint(int(k), learner.steps, learner.member(int(k)))
                next_checkpoint = learner.steps + checkpoint_every
            stats = learner.learn(learner.collect(envs))
            if progress:
                alive = np.flatnonzero(learner.alive)
                progress(learner.steps, {"return": float(np.mean([learner.recent_return(int(k)) for k in alive])),
                                         "steps_per_s": len(alive) * learner.steps / (time.perf_counter() - start),
                                         **(stats[0] if learner.n_seeds == 1 else {})})
    wall = time.perf_counter() - start
    results: list[TrainResult | str] = []
    for k in range(learner.n_seeds):
        if k in learner.diverged:
            results.append(learner.diverged[k])
            continue
        policy = learner.member(k)
        if on_checkpoint:
            on_checkpoint(k, learner.steps, policy)
        results.append(TrainResult(policy, learner.episodes[k], learner.steps, wall))
    return results


def _update(policy: StackedActorCritic, optimiser, config: PPOConfig, b_obs, b_act, b_logp, b_adv, b_ret, b_val,
            rngs: list[np.random.Generator]) -> list[dict[str, float]]:
    """``n_epochs`` of minibatch steps on every seed's (K, size, ...) rollout at once."""
    k, size = b_obs.shape[:2]
    members = torch.arange(k, device=b_obs.device)[:, None]
    stats: list[dict[str, float]] = []
    for _ in range(config.n_epochs):
        # One gather per epoch (each seed in its own order), then contiguous slices: per-
        # minibatch fancy indexing of six tensors costs more than the network on 64-sample minibatches.
        order = torch.as_tensor(np.stack([rng.permutation(size) for rng in rngs]), device=b_obs.device)
        obs, act, old_logp, adv_all, ret, old_val = (x[members, order] for x in (b_obs, b_act, b_logp, b_adv, b_ret, b_val))
        for begin in range(0, size, config.batch_size):
            batch = slice(begin, begin + config.batch_size)
            mean, value = policy(obs[:, batch])
            log_ratio = policy.log_prob(mean, act[:, batch]) - old_logp[:, batch]
            ratio = log_ratio.exp()
            adv = adv_all[:, batch]
            if config.normalize_advantage and adv.shape[1] > 1:
                adv = (adv - adv.mean(1, keepdim=True)) / (adv.std(1, keepdim=True) + 1e-8)
            # L^CLIP (Schulman et al. 2017, eq. 7), as a loss to minimise, per seed
            policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - config.clip_range, 1 + config.clip_range)).mean(1)
            if config.clip_range_vf is None:
                value_loss = 0.5 * (value - ret[:, batch]).pow(2).mean(1)
            else:
                clipped = old_val[:, batch] + (value - old_val[:, batch]).clamp(-config.clip_range_vf, config.clip_range_vf)
                value_loss = 0.5 * torch.max((value - ret[:, batch]).pow(2), (clipped - ret[:, batch]).pow(2)).mean(1)
            entropy = policy.entropy()
            loss = policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy
            optimiser.zero_grad(set_to_none=True)
            loss.sum().backward()  # the seeds' losses share no parameter: each gets its own gradient
            optimiser.step()  # clips each seed's gradient to max_grad_norm, then Adam
        with torch.no_grad():  # diagnostics of the epoch's last minibatch (as SB3 logs them)
            columns = {"approx_kl": ((ratio - 1) - log_ratio).mean(1),
                       "clip_fraction": ((ratio - 1).abs() > config.clip_range).float().mean(1),
                       "value_loss": value_loss, "entropy": entropy}
            columns = {name: values.tolist() for name, values in columns.items()}
            stats = [{name: values[s] for name, values in columns.items()} for s in range(k)]
        if config.target_kl is not None and stats[0]["approx_kl"] > config.target_kl:  # one seed only (see PPO)
            break
    return stats
