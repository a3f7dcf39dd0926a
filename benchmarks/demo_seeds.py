"""How often `vpil demo` shows the paper's point: the demo's outcome over several seeds.

    python benchmarks/demo_seeds.py --env Hopper-v5 --seeds 0 1 2 --store /work/bench/store

Each seed is one `vpil demo --seed K` (every stage seeded by K: the pool, the annotation,
the α estimate and the learners), run through the same function the command runs. The
store makes it resumable: a seed whose artifacts exist is read back, not re-run. Writes
benchmarks/results/demo_seeds_<env>.json (and one learning-curve PNG per seed beside it).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

from vpil_data.artifacts import Store
from vpil_data.demo import DemoConfig, run

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=None, help="imitation steps (default: the demo's)")
    parser.add_argument("--alpha", type=float, default=0.1)
    parser.add_argument("--store", default="/work/bench/store")
    args = parser.parse_args()
    store = Store(args.store)
    name = f"demo_seeds_{args.env.lower()}" + (f"_{args.steps}" if args.steps else "") + \
        (f"_a{args.alpha:g}" if args.alpha != 0.1 else "")
    out = RESULTS / f"{name}.json"
    previous = json.loads(out.read_text())["seeds"] if out.exists() else {}
    seeds = {}
    for seed in args.seeds:
        plot = RESULTS / f"{name}_seed{seed}.png"
        plot.unlink(missing_ok=True)  # redrawn from the store
        start = time.perf_counter()
        summary = run(DemoConfig(env_id=args.env, alpha=args.alpha, steps=args.steps, seed=seed, plot=str(plot)), store)
        policies = {a.metrics.method: a for a in summary.artifacts if a.kind == "policy"}
        tiers = summary.artifacts[0].metrics.tiers  # the demonstrators': {tier: TierSummary}
        estimate = next(a for a in summary.artifacts if a.kind == "alpha-estimate")
        record = {
            "alpha_hat": estimate.metrics.alpha,
            "final_return_mean_action": {m: p.metrics.final_return_mean for m, p in policies.items()},
            "final_normalised": {m: p.metrics.final_normalised_return for m, p in policies.items()},
            "wall_time_s": {m: p.metrics.wall_time_s for m, p in policies.items()},
            "compiler_e_nearest_the_expert": summary.compiler_e_nearest,
            "tiers_sampled_actions": {t: v.return_mean for t, v in tiers.items()},
            "plot": plot.name,
        }
        record["run_s"] = round(time.perf_counter() - start, 1)
        if str(seed) in previous and previous[str(seed)]["run_s"] > record["run_s"]:
            record["run_s"] = previous[str(seed)]["run_s"]  # read back from the store: keep the run's own time
        seeds[str(seed)] = record
        print(seed, json.dumps(record), flush=True)
    result = {"benchmark": "demo_seeds", "env": args.env, "alpha": args.alpha, "steps": args.steps,
              "seeds": {**previous, **seeds},
              "machine": {"processor": platform.processor() or platform.machine(), "python": platform.python_version()}}
    RESULTS.mkdir(exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    shown = sum(bool(s["compiler_e_nearest_the_expert"]) for s in result["seeds"].values())
    print(f"COMPILER-E nearest the expert on {shown} of {len(result['seeds'])} seeds")


if __name__ == "__main__":
    main()
