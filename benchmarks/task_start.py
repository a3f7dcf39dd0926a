"""Starting a sweep's tasks: forked from a forkserver that has imported vpil once, against
spawned (each task's process imports torch, MuJoCo and every stage again). The same small
sweep, side by side, in turn.

    python benchmarks/task_start.py --root /work/bench/task-start --pairs 3

The sweep: InvertedPendulum's demonstrators (trained once, 2,048 PPO steps, copied into each
run's store), a pool, two annotations, COMPILER and BC at two α with two seeds of 1,024 env
steps, and Figure 3's BBE estimates: many short tasks, where a task's start is much of its
cost, as in a grid's Figure-3 estimates. Each run is a fresh process (``vpil sweep`` as a user
starts it, the forkserver's start included) over a fresh copy of the store; the two sides
alternate, so a drift of the machine's speed reaches both. Writes
benchmarks/results/task_start.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results"
ROOT = Path(__file__).resolve().parent.parent
SPEC = """name = "task-start"
envs = ["InvertedPendulum-v5"]
alphas = [0.5, 0.25]
methods = ["compiler", "bc"]
seeds = [0, 1]
steps = 1024
episodes = 3
n_trajectories = 4
eval_points = 2
ppo = {{n_envs = 4, n_steps = 128, batch_size = 128, n_epochs = 2}}
demonstrators = {{"InvertedPendulum-v5" = "{demonstrators}"}}
[method_options]
compiler = {{eval_episodes = 2}}
bc = {{eval_episodes = 2}}
[figure3]
estimators = ["bbe"]
options = {{hidden = [64, 64], max_epochs = 5}}
"""


def one_run(store: str, spec: str, context: str) -> None:
    """In a child process: the sweep, with its tasks' processes from ``context``."""
    import multiprocessing

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli
    from vpil_data.sweeps import runner

    if context == "spawn":
        runner.task_process_context = lambda: multiprocessing.get_context("spawn")
    cli(args=["--store", store, "sweep", spec], standalone_mode=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, default=Path("/work/bench/task-start"))
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--one", nargs=3, metavar=("STORE", "SPEC", "CONTEXT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        return one_run(*args.one)
    sys.path.insert(0, str(ROOT))
    from vpil_data.artifacts import Store
    from vpil_data.rl import ppo
    from vpil_data.stages import demonstrators

    shutil.rmtree(args.root, ignore_errors=True)
    base = Store(args.root / "base")
    trained = demonstrators.run(demonstrators.DemonstratorsConfig(
        env_id="InvertedPendulum-v5", steps=2048, seed=1, n_checkpoints=3, screen_episodes=2, eval_episodes=3,
        name="tiny", ppo=ppo.preset("default", n_envs=4, n_steps=128, batch_size=128, n_epochs=2)), base).artifact
    spec = args.root / "task-start.toml"
    spec.write_text(SPEC.format(demonstrators=trained.ref))
    walls: dict[str, list[float]] = {"forkserver": [], "spawn": []}
    tasks = 0
    for pair in range(args.pairs):
        for context in ("forkserver", "spawn") if pair % 2 == 0 else ("spawn", "forkserver"):
            store = args.root / f"{context}-{pair}"
            shutil.copytree(base.root, store)
            start = time.perf_counter()
            subprocess.run([sys.executable, __file__, "--one", str(store), str(spec), context], check=True,
                           cwd=ROOT, stdout=subprocess.DEVNULL)
            walls[context].append(time.perf_counter() - start)
            tasks = sum(1 for _ in open(store / "sweeps" / "task-start" / "journal.jsonl"))
            print(f"pair {pair} {context}: {walls[context][-1]:.1f} s, {tasks} tasks", flush=True)
    ratios = [f / s for f, s in zip(walls["forkserver"], walls["spawn"])]
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores", "tasks": tasks,
              "wall_s": walls, "median_s": {k: statistics.median(v) for k, v in walls.items()},
              "forkserver_over_spawn": ratios, "median_ratio": statistics.median(ratios)}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "task_start.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
