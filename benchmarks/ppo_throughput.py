"""PPO throughput: vpil against Stable-Baselines3, identical settings, side by side.

    python benchmarks/ppo_throughput.py --rollouts 3 --repeats 2

Settings are the reference COMPILER's PPO2 (32 envs x 2048 steps, 4 minibatches of
16,384, 4 epochs, lr 3e-4, 64-64 tanh, raw observations), except that both learners use
separate actor and critic networks (SB3 cannot share the trunk). Runs alternate between
the learners so drift in machine speed hits both alike; the ratio is of medians.
SB3 is measured with its default DummyVecEnv (all envs in one process), the same with
torch limited to one thread (vpil's default), and with SubprocVecEnv (one process per env). Writes benchmarks/results/ppo_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

N_ENVS, N_STEPS, BATCH, EPOCHS = 32, 2048, 16384, 4
RESULTS = Path(__file__).parent / "results"


def vpil_run(env_id: str, steps: int, seed: int) -> float:
    from vpil_data.envs import EnvSpec
    from vpil_data.rl import ppo
    from vpil_data.rl.policy import PolicyConfig

    config = replace(ppo.preset("reference"), policy=PolicyConfig(shared_trunk=False), device="cpu")
    result = ppo.train(EnvSpec(env_id), config, steps, seed)
    return result.steps_per_second


def sb3_run(env_id: str, steps: int, seed: int, subprocess: bool, threads: int | None = None) -> float:
    import torch

    if threads:
        torch.set_num_threads(threads)
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    env = make_vec_env(env_id, n_envs=N_ENVS, seed=seed, vec_env_cls=SubprocVecEnv if subprocess else DummyVecEnv)
    model = PPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=BATCH, n_epochs=EPOCHS, learning_rate=3e-4,
                ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5, gamma=0.99, gae_lambda=0.95, clip_range=0.2,
                policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.Tanh}, seed=seed, device="cpu", verbose=0)
    start = time.perf_counter()
    model.learn(steps)
    elapsed = time.perf_counter() - start
    env.close()
    return model.num_timesteps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--rollouts", type=int, default=3, help="rollouts of 65,536 steps per run")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--no-subproc", action="store_true", help="skip SB3 with SubprocVecEnv")
    args = parser.parse_args()
    steps = args.rollouts * N_ENVS * N_STEPS
    rates: dict[str, list[float]] = {"vpil": [], "sb3_dummy": [], "sb3_dummy_1_thread": [], "sb3_subproc": []}
    import torch

    default_threads = torch.get_num_threads()
    for repeat in range(args.repeats):
        rates["vpil"].append(vpil_run(args.env, steps, repeat))
        rates["sb3_dummy"].append(sb3_run(args.env, steps, repeat, subprocess=False, threads=default_threads))
        rates["sb3_dummy_1_thread"].append(sb3_run(args.env, steps, repeat, subprocess=False, threads=1))
        if not args.no_subproc:
            rates["sb3_subproc"].append(sb3_run(args.env, steps, repeat, subprocess=True, threads=default_threads))
        print({k: [round(x) for x in v] for k, v in rates.items()}, flush=True)
    medians = {k: statistics.median(v) for k, v in rates.items() if v}
    result = {
        "benchmark": "ppo_throughput", "env": args.env, "env_steps_per_run": steps, "repeats": args.repeats,
        "settings": {"n_envs": N_ENVS, "n_steps": N_STEPS, "batch_size": BATCH, "n_epochs": EPOCHS, "net": "64-64 tanh"},
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "env_steps_per_s": rates, "median": medians,
        "ratio_vs_sb3_dummy": medians["vpil"] / medians["sb3_dummy"],
        "ratio_vs_sb3_dummy_1_thread": medians["vpil"] / medians["sb3_dummy_1_thread"],
        "ratio_vs_sb3_subproc": medians["vpil"] / medians["sb3_subproc"] if "sb3_subproc" in medians else None,
        "ratio_vs_best_sb3": medians["vpil"] / max(v for k, v in medians.items() if k.startswith("sb3")),
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "ppo_throughput.json").write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
