"""A sweep row in one process against one cell per process: the same grid, side by side.

    python benchmarks/rows.py --root /work/bench/rows --env Hopper-v5 --steps 100000
    python benchmarks/rows.py --root /work/bench/rows-cheetah --env HalfCheetah-v5 --steps 100000

The grid: the env's shipped demonstrators, a pool of 100 episodes per tier, pairwise
annotations at α = 0.1 … 0.5 (N = 100), COMPILER, COMPILER-E and GAIL, seeds 0–4, ``--steps``
env steps per member: 3 methods × 5 α × 5 seeds = 75 members. The data (pool, annotations,
COMPILER-E's α̂) are made first in a store of their own and copied, so both sides train
exactly the same 75 runs from the same inputs and make nothing else:

1. ``vpil sweep`` (rows: the env's 15 cells as one row, one process, one stacked learner);
2. ``vpil sweep --one-cell-per-process`` (each cell's five seeds in a process of its own,
   one after another: the local backend runs one training per two cores).

Each side's wall time is of the whole ``vpil sweep`` command (evaluations, reference episodes
and writing included); aggregate env steps per second = 75 × steps / wall. Raw ``mj_step``
of the env's model on every core (``many_seeds.raw_all_cores``) is measured before and after
each side, the CPU seconds of each side's process tree are counted (how many cores it kept
busy, and its ceiling: the rate if that CPU work filled every core), and the resident
memory of each side's process tree is sampled every second (its peak; per member: the difference of the two peaks over the difference of their members).
``--profile-steps`` adds a cProfile of a shorter row in this process, its wall time split
by part. Writes benchmarks/results/rows-<env>.json (``--out`` another file).
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from many_seeds import cumulative_times, raw_mj_step  # noqa: E402

import multiprocessing as mp  # noqa: E402

RESULTS = Path(__file__).parent / "results"
ROOT = Path(__file__).resolve().parent.parent
METHODS = ("compiler", "compiler-e", "gail")
ALPHAS = (0.1, 0.2, 0.3, 0.4, 0.5)
SEEDS = (0, 1, 2, 3, 4)


def raw_all_cores(env_id: str, steps: int) -> float:
    """Raw mj_step env steps/s of ``env_id``'s model, one process per core."""
    with mp.get_context("fork").Pool(os.cpu_count()) as workers:
        return float(sum(workers.starmap(raw_mj_step, [(steps, env_id)] * os.cpu_count())))


def spec_toml(name: str, env_id: str, steps: int) -> str:
    quoted = lambda values: ", ".join(f'"{v}"' for v in values)  # noqa: E731
    return (f'name = "{name}"\nenvs = ["{env_id}"]\nalphas = [{", ".join(map(str, ALPHAS))}]\n'
            f"methods = [{quoted(METHODS)}]\nseeds = [{', '.join(map(str, SEEDS))}]\nsteps = {steps}\n"
            "episodes = 100\nn_trajectories = 100\n")


def prepare(root: Path, spec_file: Path) -> Path:
    """The data store: demonstrators, pool, annotations and COMPILER-E's α̂ (one per seed)."""
    from vpil_data import api
    from vpil_data.artifacts.store import Store
    from vpil_data.sweeps import grid
    from vpil_data.sweeps.spec import choose

    spec = choose(str(spec_file), None)
    data = root / "data"
    store = Store(data)
    outcomes: dict[str, grid.Outcome] = {}
    for task in grid.expand(spec):
        parent = outcomes[task.depends].ref if task.depends else None
        if task.stage != "train":
            outcomes[task.key] = grid.execute(task, spec, store, parent)
            assert outcomes[task.key].status == "done", outcomes[task.key].errors
        elif task.method == "compiler-e":
            config = grid.train_config(spec, task, parent)
            api.prepare_together([dataclasses.replace(config, seed=seed) for seed in task.seeds], store)
    return data


class MemorySampler(threading.Thread):
    """The peak resident memory (MB) of a process and all its descendants, sampled every second."""

    def __init__(self, pid: int) -> None:
        super().__init__(daemon=True)
        self.pid, self.peak_mb, self.done = pid, 0.0, False

    def _tree_rss_mb(self) -> float:
        parents, rss = {}, {}
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/status") as status:
                    fields = dict(line.split(":", 1) for line in status if ":" in line)
                parents[int(entry)] = int(fields["PPid"])
                rss[int(entry)] = int(fields.get("VmRSS", "0 kB").split()[0]) / 1024
            except (OSError, KeyError, ValueError):
                continue
        tree, grown = {self.pid}, True
        while grown:
            grown = False
            for pid, parent in parents.items():
                if parent in tree and pid not in tree:
                    tree.add(pid)
                    grown = True
        return sum(rss.get(pid, 0.0) for pid in tree)

    def run(self) -> None:
        while not self.done:
            self.peak_mb = max(self.peak_mb, self._tree_rss_mb())
            time.sleep(1.0)


def children_cpu_seconds() -> float:
    """User + system CPU seconds of this process's waited-for children and their own children."""
    times = os.times()
    return times.children_user + times.children_system


def timed_sweep(store: Path, spec_file: Path, cells: bool, log: Path) -> tuple[float, float, float]:
    """Wall seconds, CPU seconds (the whole process tree: sweep, cells, env workers) and peak
    memory (MB) of one ``vpil sweep`` of the spec on ``store``."""
    command = [str(ROOT / ".venv/bin/vpil"), "--store", str(store), "sweep", str(spec_file)]
    if cells:
        command.append("--one-cell-per-process")
    start, cpu_start = time.perf_counter(), children_cpu_seconds()
    with open(log, "w") as output:
        process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT, env={**os.environ, "MUJOCO_GL": "egl"})
        sampler = MemorySampler(process.pid)
        sampler.start()
        code = process.wait()
    wall, cpu = time.perf_counter() - start, children_cpu_seconds() - cpu_start
    sampler.done = True
    if code != 0:
        raise SystemExit(f"{' '.join(command)} exited {code}: see {log}")
    return wall, cpu, sampler.peak_mb


def profile_row(data: Path, root: Path, spec_file: Path, steps: int) -> dict[str, float]:
    """cProfile of one row of the grid at ``steps`` per member, in this process; its wall time split by part."""
    from vpil_data import api
    from vpil_data.artifacts.store import Store
    from vpil_data.sweeps import grid
    from vpil_data.sweeps.spec import choose

    store_root = root / "profile"
    shutil.rmtree(store_root, ignore_errors=True)
    shutil.copytree(data, store_root)
    spec = choose(str(spec_file), None)
    store = Store(store_root)
    tasks, outcomes = grid.expand(spec), {}
    configs = []
    for task in tasks:
        parent = outcomes[task.depends].ref if task.depends else None
        if task.stage != "train":
            outcomes[task.key] = grid.execute(task, spec, store, parent)
            continue
        config = grid.train_config(spec, task, parent)
        configs += [dataclasses.replace(config, seed=seed, steps=steps, eval_every=steps // 2) for seed in task.seeds]
    configs = api.prepare_together(configs, store)
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.enable()
    api.train_together(configs, store)
    profiler.disable()
    wall = time.perf_counter() - start
    cumulative, stepping = cumulative_times(profiler)
    get = lambda file, name: cumulative.get((file, name), 0.0)  # noqa: E731
    parts = {
        "env stepping (collection)": stepping,
        "policy inference and bookkeeping (collection)": get("ppo.py", "collect") - stepping,
        "PPO update (all members at once)": get("ppo.py", "learn"),
        "discriminators: policy rows, update and reward (per part)": (
            get("adversarial.py", "round") - get("ppo.py", "collect") - get("ppo.py", "learn")),
        "evaluation during training (all members at once)": get("loop.py", "evaluate"),
        "reference episodes (random policy, expert in both modes)": get("loop.py", "reference_returns"),
        "final sampled-action evaluation": get("loop.py", "evaluate_policies"),
    }
    parts["other (building the sources, writing the artifacts)"] = wall - sum(parts.values())
    return {"wall_s": round(wall, 1), "steps_per_member": steps, "members": len(configs),
            **{name: round(seconds / wall, 3) for name, seconds in parts.items()}}


def identical_policies(rows_store: Path, cells_store: Path) -> tuple[int, int]:
    """How many of the rows side's policies have a twin of the same fingerprint on the cells side
    with the same bytes (policy, curve, training episodes, evaluation) and metrics (timings and
    the record of what trained together aside); and how many policies there are."""
    import hashlib

    def policies(root: Path) -> dict[str, tuple[Path, dict]]:
        found = {}
        for path in root.glob("policy/*/*/manifest.json"):
            manifest = json.loads(path.read_text())
            found[manifest["fingerprint"]] = (path.parent, manifest)
        return found

    digest = lambda path: hashlib.sha256(path.read_bytes()).hexdigest()  # noqa: E731
    aside = {"wall_time_s", "members_together", "seeds_together"}
    metrics = lambda manifest: {k: v for k, v in manifest["metrics"].items() if k not in aside}  # noqa: E731
    ours, theirs = policies(rows_store), policies(cells_store)
    same = 0
    for fingerprint, (folder, manifest) in ours.items():
        if fingerprint not in theirs:
            continue
        other, twin = theirs[fingerprint]
        files = ("policy.pt", "curve.parquet", "training_episodes.parquet", "evaluation.json")
        same += all(digest(folder / f) == digest(other / f) for f in files) and metrics(manifest) == metrics(twin)
    return same, len(ours)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, required=True, help="a folder for the stores (made anew)")
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--profile-steps", type=int, default=0, help="steps per member of a profiled row (0: none)")
    parser.add_argument("--sides", default="rows,cells", help="which sides to time, in order")
    parser.add_argument("--out", type=Path, default=None,
                        help="the results file (default benchmarks/results/rows-<env>.json; a run merges into it)")
    args = parser.parse_args()
    args.root.mkdir(parents=True, exist_ok=True)
    spec_file = args.root / "grid.toml"
    spec_file.write_text(spec_toml("rows-bench", args.env, args.steps))
    data = args.root / "data" if (args.root / "data").exists() else prepare(args.root, spec_file)
    members = len(METHODS) * len(ALPHAS) * len(SEEDS)
    record: dict = {"benchmark": "rows", "env": args.env, "steps_per_member": args.steps, "members": members,
                    "machine": {"platform": platform.platform(), "python": platform.python_version(),
                                "cores": os.cpu_count()}, "sides": {}}
    for side in args.sides.split(","):
        store = args.root / side
        shutil.rmtree(store, ignore_errors=True)
        shutil.copytree(data, store)
        raw_before = raw_all_cores(args.env, 20_000)
        wall, cpu, peak = timed_sweep(store, spec_file, side == "cells", args.root / f"{side}.log")
        raw_after = raw_all_cores(args.env, 20_000)
        rate, raw = members * args.steps / wall, (raw_before + raw_after) / 2
        # The ceiling: the rate if the same CPU work kept every core busy the whole time.
        ceiling = members * args.steps / (cpu / os.cpu_count())
        record["sides"][side] = {"wall_s": round(wall, 1), "env_steps_per_s": round(rate), "peak_memory_mb": round(peak),
                                 "raw_mj_step_before": round(raw_before), "raw_mj_step_after": round(raw_after),
                                 "of_raw_mj_step": round(rate / raw, 3), "cpu_s": round(cpu, 1),
                                 "cores_busy": round(cpu / wall, 2), "ceiling_env_steps_per_s": round(ceiling),
                                 "ceiling_of_raw_mj_step": round(ceiling / raw, 3)}
        print(side, record["sides"][side], flush=True)
    sides = record["sides"]
    if {"rows", "cells"} <= set(sides):
        record["rows_over_cells"] = round(sides["rows"]["env_steps_per_s"] / sides["cells"]["env_steps_per_s"], 2)
        per_cell = len(SEEDS)  # one cell's process holds its five seeds
        record["memory_per_member_mb"] = round((sides["rows"]["peak_memory_mb"] - sides["cells"]["peak_memory_mb"])
                                               / (members - per_cell), 1)
        same, count = identical_policies(args.root / "rows", args.root / "cells")
        record["identical_policies"] = f"{same} of {count}"
        print(f"rows / cells: {record['rows_over_cells']}x; memory per member {record['memory_per_member_mb']} MB; "
              f"{same} of {count} policies byte-identical on both sides")
    if args.profile_steps:
        record["profile"] = profile_row(data, args.root, spec_file, args.profile_steps)
        print(record["profile"])
    out = args.out or RESULTS / f"rows-{args.env.split('-')[0].lower()}.json"
    previous = json.loads(out.read_text()) if out.exists() else {}
    out.write_text(json.dumps({**previous, **record, "sides": {**previous.get("sides", {}), **record["sides"]}},
                              indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
