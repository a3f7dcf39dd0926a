"""Why AIRL and CAIL fail in the contenders sweep: their policies' final log std, beside GAIL's
and COMPILER's, and AIRL/CAIL with the clipped action's log π beside the paper's sampled one.

    vpil --store /work/bench/store sweep benchmarks/sweeps/contenders.toml
    vpil --store /work/bench/store sweep benchmarks/sweeps/contenders-airl-clipped.toml
    python benchmarks/airl_widening.py --store /work/bench/store

Reads the two sweeps' policies from the store (trains nothing): per cell and seed, the final
mean-action return and the mean over action dims of the policy's log std. Writes
benchmarks/results/airl_widening.json and prints one line per cell.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.kinds.policy import Policy
from vpil_data.sweeps.runner import Journal, lookup

RESULTS = Path(__file__).parent / "results"
SWEEPS = {"contenders": "sampled", "contenders-airl-clipped": "clipped"}  # sweep -> AIRL's log π
SHOWN = ("airl", "cail", "gail", "compiler", "compiler-e", "compiler-e-km")


def cells(store: Store, sweep: str, log_probability: str) -> list[dict]:
    journal = Journal(store, sweep)
    tasks, outcomes = lookup(journal.spec(), store, journal)
    found = []
    for task in tasks:
        if task.stage != "train" or task.method not in SHOWN or outcomes[task.key].status != "done":
            continue
        policies = [Policy.resolve(store, ref) for ref in outcomes[task.key].refs.values()]
        found.append({"env": task.env_id, "alpha": task.alpha, "method": task.method,
                      "log_probability": log_probability if task.method in ("airl", "cail") else None,
                      "refs": [p.ref for p in policies],
                      "returns": [p.metrics.final_return_mean for p in policies],
                      "log_std": [float(p.load().log_std.detach().mean()) for p in policies]})
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, required=True)
    store = Store(parser.parse_args().store)
    rows = [row for sweep, mode in SWEEPS.items() for row in cells(store, sweep, mode)]
    for row in rows:
        label = row["method"] + (f" ({row['log_probability']})" if row["log_probability"] else "")
        print(f"{row['env']:<15} α={row['alpha']:<4} {label:<16} return {np.mean(row['returns']):8.1f}  "
              f"seeds {', '.join(f'{r:.0f}' for r in row['returns']):<22} log std "
              f"{', '.join(f'{s:+.2f}' for s in row['log_std'])}")
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "airl_widening.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
