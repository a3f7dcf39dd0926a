"""What an off-policy actor-critic costs on this machine: Stable-Baselines3's TD3 and SAC on
Hopper-v5 with their usual MuJoCo settings (256-256 networks, batch 256, one gradient step
per env step), against vpil's ARS on the same env, side by side.

    python benchmarks/offpolicy_cost.py --steps 4000

This is the measurement behind the choice of ARS for the shipped demonstrators: it times
the learning phase only (learning starts after 1,000 random steps) and extrapolates to the
million steps TD3 or SAC needs on Hopper. Writes benchmarks/results/offpolicy_cost.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
WARMUP = 1_000


def sb3_rate(algo: str, env_id: str, steps: int) -> float:
    import torch
    from stable_baselines3 import SAC, TD3

    torch.set_num_threads(1)  # a second thread only spins when the machine is shared
    model = {"td3": TD3, "sac": SAC}[algo]("MlpPolicy", env_id, learning_starts=WARMUP, batch_size=256,
                                           policy_kwargs={"net_arch": [256, 256]}, seed=0, device="cpu", verbose=0)
    model.learn(WARMUP)
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def ars_rate(env_id: str, steps: int) -> float:
    from vpil_data.envs import EnvSpec
    from vpil_data.rl import ars

    return ars.train(EnvSpec(env_id), ars.preset(env_id), steps, 0).steps_per_second


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=4_000, help="timed env steps of TD3 and SAC")
    args = parser.parse_args()
    rates = {"sb3_td3": sb3_rate("td3", args.env, args.steps), "sb3_sac": sb3_rate("sac", args.env, args.steps),
             "vpil_ars": ars_rate(args.env, 300_000)}
    result = {"benchmark": "offpolicy_cost", "env": args.env, "timed_steps": args.steps, "steps_per_s": rates,
              "hours_per_million_steps": {k: 1e6 / v / 3600 for k, v in rates.items()},
              "machine": {"cpus": os.cpu_count(), "processor": platform.processor() or platform.machine(),
                          "python": platform.python_version()}}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "offpolicy_cost.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
