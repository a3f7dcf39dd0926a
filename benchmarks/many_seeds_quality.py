"""Quality of seeds trained together: five COMPILER seeds at α = 0.1 and 0.3 in one process each.

    python benchmarks/many_seeds_quality.py --store /work/bench/store --pool builtin-hopper-pool@1 \\
        --steps 500000 --seeds 0 1 2 3 4

For each α: an annotation of N = 100 trajectories of the pool (annotation seed 0), then
``vpil train --method compiler --seeds ...`` (the batched path). Then seed 0 at the first α
alone, under another name, as the side-by-side check: its policy file must be the batched
seed 0's, byte for byte. Resumable through the store: a rerun trains only what is missing.
Writes benchmarks/results/many_seeds_quality.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import platform
from pathlib import Path

import numpy as np

from vpil_data import api
from vpil_data.artifacts.store import Store
from vpil_data.kinds.policy import POLICY_FILE

RESULTS = Path(__file__).parent / "results"


class Reporter:
    """Prints progress about every 50,000 env steps (the log of a long run)."""

    def __init__(self, label: str) -> None:
        self.label, self.next = label, 0

    def __call__(self, task, completed, total, **fields) -> None:
        if task == "train" and completed >= self.next:
            shown = {k: round(v, 3) for k, v in fields.items() if isinstance(v, (int, float))}
            print(f"{self.label} {completed} {shown}", flush=True)
            self.next = completed + 50_000


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--pool", required=True)
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.3])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=500_000)
    parser.add_argument("--out", type=Path, default=RESULTS / "many_seeds_quality.json")
    args = parser.parse_args()
    store = Store(args.store)
    record = {"benchmark": "many_seeds_quality", "pool": args.pool, "steps": args.steps, "seeds": args.seeds,
              "machine": {"platform": platform.platform(), "python": platform.python_version()}, "alphas": {}}
    first = None
    for alpha in args.alphas:
        annotation = api.run(api.AnnotateConfig(args.pool, alpha, 100, seed=0, name=f"seeds-quality-a{alpha}"),
                             store).artifact
        config = api.TrainConfig(annotation.ref, "compiler", steps=args.steps, name=f"seeds-quality-a{alpha}-compiler")
        results = api.run_seeds(config, args.seeds, store, Reporter(f"α={alpha} batch"))
        policies = [r.artifact for r in results if not isinstance(r, Exception)]
        first = first or (config, policies[0])
        finals = [p.metrics.final_return_mean for p in policies]
        record["alphas"][str(alpha)] = {
            "runs": [{"seed": p.config["seed"], "policy": p.ref, "final_return_mean": p.metrics.final_return_mean,
                      "final_normalised_return": p.metrics.final_normalised_return,
                      "train_return_last100": p.metrics.train_return_last100, "wall_time_s": p.metrics.wall_time_s,
                      "seeds_together": p.metrics.seeds_together} for p in policies],
            "final_return_mean": float(np.mean(finals)), "final_return_std": float(np.std(finals)),
            "final_normalised_mean": float(np.mean([p.metrics.final_normalised_return for p in policies])),
            "diverged": [str(r) for r in results if isinstance(r, Exception)],
        }
        print(f"α={alpha}: final returns {[round(f) for f in finals]}", flush=True)
    config, batched = first
    solo_config = dataclasses.replace(config, seed=batched.config["seed"], name=f"{config.name}-solo")
    solo = api.run(solo_config, store, Reporter("solo")).artifact
    record["solo_check"] = {"batched": batched.ref, "solo": solo.ref,
                            "same_policy_file": sha256(batched.file(POLICY_FILE)) == sha256(solo.file(POLICY_FILE)),
                            "batched_final_return": batched.metrics.final_return_mean,
                            "solo_final_return": solo.metrics.final_return_mean,
                            "batched_wall_time_s": batched.metrics.wall_time_s,
                            "solo_wall_time_s": solo.metrics.wall_time_s}
    print(record["solo_check"], flush=True)
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
