"""PPO quality: mean return on Hopper-v5 within 1M env steps (RL Zoo PPO: 2,410).

    python benchmarks/ppo_quality.py --steps 1000000 --seeds 0 1

Writes benchmarks/results/ppo_quality.json and ppo_quality.png: per seed the final
deterministic evaluation (10 episodes on unseen seeds), the mean return of the last 100
training episodes (the paper's metric), the wall time and the learning curve.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from vpil_data.envs import EnvSpec
from vpil_data.rl import ppo
from vpil_data.rl.rollout import evaluate
from vpil_data.report import plots

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--preset", default="default")
    args = parser.parse_args()
    spec = EnvSpec(args.env)
    runs = []
    for seed in args.seeds:
        start = time.perf_counter()
        last_print = [0]

        def report(step, stats):
            if step - last_print[0] >= 50_000:
                last_print[0] = step
                print(f"seed {seed} step {step:>8} return {stats['return']:8.1f} {stats['steps_per_s']:7.0f} steps/s", flush=True)

        result = ppo.train(spec, ppo.preset(args.preset), args.steps, seed, progress=report)
        returns, _ = evaluate(result.policy, spec, range(10_000, 10_010), deterministic=True)
        curve = [(s, r) for s, r, _ in result.episodes]
        runs.append({
            "seed": seed,
            "env_steps": result.env_steps,
            "wall_time_s": round(time.perf_counter() - start, 1),
            "train_steps_per_s": round(result.steps_per_second, 1),
            "eval_return_mean": float(returns.mean()),
            "eval_return_std": float(returns.std()),
            "last100_train_return": float(np.mean([r for _, r in curve[-100:]])),
            "curve": curve[:: max(1, len(curve) // 400)],
        })
        print(json.dumps({k: v for k, v in runs[-1].items() if k != "curve"}), flush=True)
    RESULTS.mkdir(exist_ok=True)
    out = {"benchmark": "ppo_quality", "env": args.env, "preset": args.preset, "config": ppo.preset(args.preset).to_dict(),
           "machine": f"{platform.processor() or platform.machine()}, {__import__('os').cpu_count()} cores", "runs": runs}
    (RESULTS / f"ppo_quality_{args.env}.json").write_text(json.dumps(out, indent=1))
    try:
        fig = plots.figure((6, 3.5))
        ax = fig.subplots()
        for run in runs:
            steps, rets = zip(*run["curve"])
            window = 20
            smooth = np.convolve(rets, np.ones(window) / window, mode="valid")
            ax.plot(steps[window - 1:], smooth, label=f"seed {run['seed']}")
        ax.axhline(2000, color="grey", ls="--", lw=1, label="target 2,000")
        ax.set_xlabel("env steps"), ax.set_ylabel("training episode return"), ax.set_title(f"vpil PPO on {args.env}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(RESULTS / f"ppo_quality_{args.env}.png", dpi=110)
    except ImportError:
        pass


if __name__ == "__main__":
    main()
