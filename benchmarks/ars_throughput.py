"""ARS throughput and quality: vpil against sb3-contrib's ARS, identical settings, side by side.

    python benchmarks/ars_throughput.py --steps 500000 --repeats 2

Settings are the ARS paper's Hopper ones (vpil's ``ars.preset("Hopper-v5")``): 8 directions,
the top 4, step 0.01, noise 0.025, running observation normalisation (V2; sb3-contrib
through VecNormalize without reward scaling, as the RL Zoo does), the survival bonus
removed while training (sb3-contrib's ``alive_bonus_offset=-1``), a zero linear policy at
the start, one episode per perturbation. sb3-contrib is measured in one process and with
its AsyncEval over as many worker processes as vpil uses (2 on this machine). Runs
alternate between the learners; ratios are of medians. The final policy of every run is
scored over 10 episodes with its mean action, so the speed is not bought with quality.
Writes benchmarks/results/ars_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
EVAL_SEEDS = list(range(10_000, 10_010))


def vpil_run(env_id: str, steps: int, seed: int) -> tuple[float, float]:
    from vpil_data.envs import EnvSpec
    from vpil_data.rl import ars
    from vpil_data.rl.rollout import evaluate

    spec = EnvSpec(env_id)
    result = ars.train(spec, ars.preset(env_id), steps, seed)
    returns, _ = evaluate(result.policy, spec, EVAL_SEEDS, deterministic=True)
    return result.steps_per_second, float(returns.mean())


def sb3_run(env_id: str, steps: int, seed: int, workers: int) -> tuple[float, float]:
    import numpy as np
    from sb3_contrib import ARS
    from sb3_contrib.common.vec_env import AsyncEval
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from vpil_data.rl import ars

    preset = ars.preset(env_id)

    def make():
        return VecNormalize(make_vec_env(env_id, n_envs=1), norm_reward=False)

    env = VecNormalize(make_vec_env(env_id, n_envs=1, seed=seed), norm_reward=False)
    model = ARS("LinearPolicy", env, n_delta=preset.n_directions, n_top=preset.top_directions,
                learning_rate=preset.step_size, delta_std=preset.noise, alive_bonus_offset=-preset.reward_shift,
                zero_policy=True, seed=seed, device="cpu", verbose=0)
    async_eval = AsyncEval([make for _ in range(workers)], model.policy) if workers > 1 else None
    start = time.perf_counter()
    model.learn(steps, async_eval=async_eval)
    elapsed = time.perf_counter() - start
    if async_eval is not None:
        async_eval.close()
    env.training = False
    returns = []
    for seed_ in EVAL_SEEDS:  # the same reset seeds as vpil's evaluation
        single = make_vec_env(env_id, n_envs=1)
        single.seed(seed_)
        obs, done, total = single.reset(), False, 0.0
        while not done:
            action, _ = model.predict(env.normalize_obs(obs), deterministic=True)
            obs, reward, dones, _ = single.step(action)
            total, done = total + float(reward[0]), bool(dones[0])
        returns.append(total)
        single.close()
    env.close()
    return model.num_timesteps / elapsed, float(np.mean(returns))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    workers = os.cpu_count() or 1
    runs: dict[str, list[tuple[float, float]]] = {"vpil": [], "sb3_contrib_1_process": [], f"sb3_contrib_async_{workers}": []}
    for repeat in range(args.repeats):
        runs["vpil"].append(vpil_run(args.env, args.steps, repeat))
        runs["sb3_contrib_1_process"].append(sb3_run(args.env, args.steps, repeat, workers=1))
        runs[f"sb3_contrib_async_{workers}"].append(sb3_run(args.env, args.steps, repeat, workers=workers))
        print({k: [(round(s), round(r)) for s, r in v] for k, v in runs.items()}, flush=True)
    rates = {k: statistics.median(s for s, _ in v) for k, v in runs.items()}
    result = {
        "benchmark": "ars_throughput", "env": args.env, "env_steps_per_run": args.steps, "repeats": args.repeats,
        "settings": "ars.preset(env): ARS paper's per-env settings, V2 normalisation, survival bonus removed",
        "runs": {k: [{"steps_per_s": s, "final_return_mean_action": r} for s, r in v] for k, v in runs.items()},
        "median_steps_per_s": rates,
        "ratios": {f"vpil_over_{k}": rates["vpil"] / v for k, v in rates.items() if k != "vpil"},
        "machine": {"cpus": workers, "processor": platform.processor() or platform.machine(),
                    "python": platform.python_version()},
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "ars_throughput.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result["median_steps_per_s"], indent=2), json.dumps(result["ratios"], indent=2))


if __name__ == "__main__":
    main()
