"""`vpil demo`'s α̂ on its documented seeds (docs/benchmarks.md, "The demo"): within 0.1 of α?

    python benchmarks/demo_alpha.py --store /work/bench/store

Runs the demo's own demonstrators, pool, annotation and estimate (:func:`vpil_data.demo.alpha_stages`,
what `vpil demo --seed K` runs before it trains) for HalfCheetah seeds 0, 1, 2 and Hopper seed 0,
and prints α, the realised α (from the annotation's truth file: evaluation only), α̂, its
interval and flags. Writes benchmarks/results/demo_alpha.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vpil_data.artifacts.store import Store
from vpil_data.demo import DemoConfig, alpha_stages

RUNS = (("HalfCheetah-v5", 0), ("HalfCheetah-v5", 1), ("HalfCheetah-v5", 2), ("Hopper-v5", 0))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default="vpil-store")
    args = parser.parse_args()
    store, rows = Store(args.store), []
    for env_id, seed in RUNS:
        config = DemoConfig(env_id=env_id, seed=seed)
        _, _, annotated, estimated = alpha_stages(config, store)
        realised = annotated.artifact.truth()["realised_alpha"]
        m = estimated.artifact.metrics
        rows.append({"env": env_id, "seed": seed, "alpha": config.alpha, "realised_alpha": realised,
                     "estimator": estimated.artifact.estimator, "alpha_hat": m.alpha, "interval": m.alpha_interval,
                     "flags": m.flags, "within_0.1": abs(m.alpha - config.alpha) <= 0.1})
        print(json.dumps(rows[-1]), flush=True)
    (Path(__file__).parent / "results" / "demo_alpha.json").write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
