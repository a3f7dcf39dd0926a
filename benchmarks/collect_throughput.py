"""Collection speed: `vpil collect` env steps/s against the raw gymnasium step rate.

    python benchmarks/collect_throughput.py --episodes 20

Trains small Hopper-v5 demonstrators (their quality does not matter here), then measures
side by side in one run:
  - raw gymnasium: one env, `env.step` with random actions, no policy, nothing recorded;
  - gymnasium + policy: what a user writes by hand, one env, the expert policy acting,
    steps recorded into Python lists;
  - `vpil collect`: the whole stage (8 envs over the 2 cores, policy inference, recording,
    HDF5 + Parquet writing, hashing), steps counted from the pool.
Writes benchmarks/results/collect_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from vpil_data.artifacts import Store
from vpil_data.rl import ppo
from vpil_data.stages import collect, demonstrators
from vpil_data.kinds import Demonstrators

RESULTS = Path(__file__).parent / "results"


def raw_gym(env_id: str, steps: int) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(low, high))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def gym_with_policy(env_id: str, policy, steps: int) -> float:
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    low, high = env.action_space.low, env.action_space.high
    observations, actions = [], []
    start = time.perf_counter()
    for _ in range(steps):
        action = np.clip(policy.act(obs[None])[0], low, high)
        observations.append(obs)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--train-steps", type=int, default=100_000)
    parser.add_argument("--episodes", type=int, default=20, help="per tier")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as root:
        store = Store(Path(root) / "store")
        trained = demonstrators.run(demonstrators.DemonstratorsConfig(
            env_id=args.env, steps=args.train_steps, n_checkpoints=5, screen_episodes=2, eval_episodes=2,
            ppo=ppo.preset("default")), store).artifact
        expert = Demonstrators.of(trained).policy("expert")
        start = time.perf_counter()
        pool = collect.run(collect.CollectConfig(trained.ref, episodes=args.episodes), store).artifact
        stage_wall = time.perf_counter() - start
        steps = pool.metrics.total_steps
        vpil_rate = steps / stage_wall
        raw_rate = raw_gym(args.env, min(steps, 30_000))
        policy_rate = gym_with_policy(args.env, expert, min(steps, 30_000))
    result = {
        "benchmark": "collect_throughput", "env": args.env, "pool_steps": steps, "pool_episodes": pool.metrics.episodes,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "env_steps_per_s": {"raw_gymnasium": raw_rate, "gymnasium_with_policy": policy_rate,
                            "vpil_collect_stage": vpil_rate, "vpil_rollout_only": pool.metrics.collect_steps_per_s},
        "ratio_vpil_stage_vs_raw_gymnasium": vpil_rate / raw_rate,
        "ratio_vpil_stage_vs_gymnasium_with_policy": vpil_rate / policy_rate,
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "collect_throughput.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
