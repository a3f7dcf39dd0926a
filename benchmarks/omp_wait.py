"""An α̂ estimate alone, beside a training and beside another estimate, with torch's OpenMP
threads spinning while they wait (OMP_WAIT_POLICY=ACTIVE; libgomp spins for a while when
nothing is set) and sleeping (PASSIVE, what the test suite sets). The estimate is Figure 3's
(BBE, both directions, the measured protocol's classifier, two intra-op threads). The
training beside it is GAIL with its default single torch thread and its env workers, as in a
sweep where an estimate runs beside a row; the other estimate is the same with another seed,
as two test workers each training a classifier.

    python benchmarks/omp_wait.py --store /work/bench/store --annotation builtin-hopper-annotation@1

The store is copied first (each estimate is written with --force into the copy). The cases
alternate within each repeat, so a drift of the machine's speed reaches all of them.
Writes benchmarks/results/omp_wait.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
ROOT = Path(__file__).resolve().parent.parent
VPIL = [sys.executable, "-m", "vpil_cli"]


def timed_estimate(store: Path, annotation: str, policy: str, seed: int) -> float:
    command = [*VPIL, "--store", str(store), "estimate-alpha", "--annotation", annotation, "--estimator", "bbe",
               "--direction", "both", "--seed", str(seed), "--force"]
    start = time.perf_counter()
    subprocess.run(command, check=True, cwd=ROOT, stdout=subprocess.DEVNULL,
                   env={**os.environ, "OMP_WAIT_POLICY": policy})
    return time.perf_counter() - start


def classifier_load() -> None:
    """Another estimate's classifier, until stopped: the measured protocol's network and batch,
    Adam, two intra-op threads (the classifier's default), on random rows."""
    import torch

    from vpil_data.mpe.classifier import ClassifierConfig

    config = ClassifierConfig()
    torch.set_num_threads(config.threads)
    widths = (17, *config.hidden, 1)  # Hopper's (s, a) is 11 + 3 wide; the width hardly matters here
    layers = [layer for a, b in zip(widths, widths[1:]) for layer in (torch.nn.Linear(a, b), torch.nn.ReLU())][:-1]
    net = torch.nn.Sequential(*layers)
    optimizer = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    rows = torch.randn(config.batch_size, widths[0])
    while True:
        optimizer.zero_grad()
        net(rows).square().mean().backward()
        optimizer.step()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", type=Path)
    parser.add_argument("--annotation", required=True)
    parser.add_argument("--root", type=Path, default=Path("/work/bench/omp-wait"))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--classifier-load", action="store_true", help=argparse.SUPPRESS)
    if "--classifier-load" in sys.argv:
        return classifier_load()
    args = parser.parse_args()
    shutil.rmtree(args.root, ignore_errors=True)
    store = args.root / "store"
    shutil.copytree(args.store, store)
    walls: dict[str, list[float]] = {}
    seed = 0
    for repeat in range(args.repeats):
        for beside in ("alone", "beside a training", "beside an estimate"):
            for policy in ("ACTIVE", "PASSIVE") if repeat % 2 == 0 else ("PASSIVE", "ACTIVE"):
                load = None
                if beside != "alone":  # a load that outlasts the estimate, stopped after it
                    work = ([*VPIL, "--store", str(store), "train", "--annotation", args.annotation, "--method", "gail",
                             "--steps", "5000000", "--force"] if beside == "beside a training" else
                            [sys.executable, __file__, "--classifier-load"])
                    load = subprocess.Popen(work, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                            env={**os.environ, "OMP_WAIT_POLICY": policy})
                    time.sleep(20)  # past its start-up, into its work
                seed += 1
                wall = timed_estimate(store, args.annotation, policy, seed)
                if load is not None:
                    load.send_signal(signal.SIGINT if beside == "beside a training" else signal.SIGKILL)
                    load.wait()
                case = f"{policy} {beside}"
                walls.setdefault(case, []).append(wall)
                print(f"repeat {repeat} {case}: {wall:.1f} s", flush=True)
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
              "annotation": args.annotation, "wall_s": walls,
              "median_s": {case: statistics.median(v) for case, v in walls.items()}}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "omp_wait.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result["median_s"], indent=2))


if __name__ == "__main__":
    main()
