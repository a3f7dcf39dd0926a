"""Many seeds in one process: K COMPILER seeds trained together against one solo run.

    python benchmarks/many_seeds.py --store /work/bench/store --annotation builtin-hopper-annotation@1 \\
        --steps 100000 --seeds 5 --profile-steps 50000

Three measurements, all on Hopper-v5 with the default PPO preset, in one run:

1. **Throughput**: ``vpil train --method compiler`` of one seed, then of K seeds with
   ``--seeds`` (the batched path), the same budget per seed, evaluation included.
   Aggregate env steps per second = K × steps / wall time; the ratio is batched / solo.
2. **Rollout side**: the batched stepping (K × 8 envs on the VecEnv workers, the stacked
   policy acting) against raw ``mj_step`` on every core (one process per core stepping
   its own Hopper model with random controls, no Python env, no policy).
   CPU time (this process and its VecEnv workers) is measured too: the batched run's CPU
   seconds over the cores is the shortest wall time any schedule of the same work could
   reach, so ``batched_over_solo_ceiling_all_cores_busy`` bounds what overlapping alone buys.
3. **Where the time goes**: a cProfile of a shorter batched run (a run of its own: the
   profiler's per-call cost would slow the timed one), its wall time split into env
   stepping, policy inference (the rest of collection), PPO update, discriminator update
   and reward, and evaluation.

The runs write policies named ``bench-seeds-*`` into --store (with --force, so each run
trains). Writes benchmarks/results/many_seeds.json.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import multiprocessing as mp
import os
import platform
import pstats
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).parent / "results"


def raw_mj_step(steps: int, env_id: str = "Hopper-v5") -> float:
    """mj_step of ``env_id``'s model with random controls, ``steps`` times; returns env steps/s."""
    import gymnasium

    env = gymnasium.make(env_id)
    model, data = env.unwrapped.model, env.unwrapped.data
    import mujoco

    rng = np.random.default_rng(0)
    controls = rng.uniform(-1, 1, (1000, model.nu))
    frame_skip = env.unwrapped.frame_skip
    start = time.perf_counter()
    for i in range(steps):
        data.ctrl[:] = controls[i % 1000]
        mujoco.mj_step(model, data, nstep=frame_skip)  # one env step is frame_skip physics steps
        if i % 1000 == 999:
            mujoco.mj_resetData(model, data)
    return steps / (time.perf_counter() - start)


def raw_all_cores(steps: int) -> float:
    with mp.get_context("fork").Pool(os.cpu_count()) as workers:
        return float(sum(workers.map(raw_mj_step, [steps] * os.cpu_count())))


def batched_stepping(k: int, steps: int) -> float:
    """Env steps/s of K seeds' envs stepped by the VecEnv workers, the stacked policy acting."""
    import torch

    from vpil_data.envs.spec import EnvSpec
    from vpil_data.rl import ppo
    from vpil_data.rl.vec_env import VecEnv

    spec = EnvSpec("Hopper-v5")
    config = ppo.preset("default", n_steps=steps)
    learner = ppo.PPO(spec.describe(), config, 10**7, list(range(k)))
    with VecEnv(spec, k * config.n_envs) as envs, torch.no_grad():
        learner.start(envs)
        learner.collect(envs)  # warm
        start = time.perf_counter()
        learner.collect(envs)
        return k * config.n_envs * steps / (time.perf_counter() - start)


def cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children (the VecEnv workers)."""
    times = os.times()
    return times.user + times.system + times.children_user + times.children_system


def train(store, annotation: str, seeds: list[int], steps: int, profile: bool = False):
    """One ``api.run_seeds`` of COMPILER; returns (results, wall s, CPU s, profiler or None)."""
    from vpil_data import api

    config = api.TrainConfig(annotation=annotation, method="compiler", steps=steps, name=f"bench-seeds-k{len(seeds)}")
    profiler = cProfile.Profile() if profile else None
    start, cpu_start = time.perf_counter(), cpu_seconds()
    if profiler:
        profiler.enable()
    results = api.run_seeds(config, seeds, store, force=True)
    if profiler:
        profiler.disable()
    return results, time.perf_counter() - start, cpu_seconds() - cpu_start, profiler


def cumulative_times(profiler: cProfile.Profile) -> tuple[dict[tuple[str, str], float], float]:
    """Cumulative seconds per (file name, function) of a profiled run, and the seconds of env
    stepping called from PPO's collection."""
    cumulative: dict[tuple[str, str], float] = {}
    stepping_in_collection = 0.0
    for (path, _, name), (_, _, _, total, callers) in pstats.Stats(profiler).stats.items():
        key = (Path(path).name, name)
        cumulative[key] = cumulative.get(key, 0.0) + total
        if key == ("vec_env.py", "step"):
            stepping_in_collection += sum(c[3] for (caller_path, _, caller), c in callers.items()
                                          if Path(caller_path).name == "ppo.py" and caller == "collect")
    return cumulative, stepping_in_collection


def breakdown(profiler: cProfile.Profile, wall: float) -> dict[str, float]:
    """Fractions of the profiled run's wall time in each part, from cumulative times."""
    cumulative, stepping_in_collection = cumulative_times(profiler)
    get = lambda file, name: cumulative.get((file, name), 0.0)  # noqa: E731
    parts = {
        "env stepping (collection)": stepping_in_collection,
        "policy inference and bookkeeping (collection)": get("ppo.py", "collect") - stepping_in_collection,
        "PPO update": get("ppo.py", "learn"),
        "discriminator update and reward": get("discriminator.py", "update") + get("discriminator.py", "reward"),
        "evaluation during training": get("train.py", "evaluate_all"),
        "references (expert and random policy episodes)": get("train.py", "reference_returns"),
    }
    parts["other (final evaluation, writing)"] = wall - sum(parts.values())
    return {name: round(seconds / wall, 3) for name, seconds in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", required=True)
    parser.add_argument("--annotation", required=True)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--profile-steps", type=int, default=50_000, help="steps per seed of the profiled run")
    parser.add_argument("--out", type=Path, default=RESULTS / "many_seeds.json")
    args = parser.parse_args()
    from vpil_data.artifacts.store import Store

    store = Store(args.store)
    raw = raw_all_cores(20_000)
    stepped = batched_stepping(args.seeds, 512)
    print(f"raw mj_step on {os.cpu_count()} cores {raw:,.0f} steps/s; batched stepping of {args.seeds} seeds "
          f"{stepped:,.0f} steps/s ({stepped / raw:.0%})", flush=True)
    cores = os.cpu_count() or 1
    _, solo_wall, solo_cpu, _ = train(store, args.annotation, [0], args.steps)
    solo = args.steps / solo_wall
    print(f"solo: {args.steps:,} steps in {solo_wall:.0f} s, {solo:,.0f} steps/s, {solo_cpu / solo_wall:.2f} cores busy",
          flush=True)
    results, batch_wall, batch_cpu, _ = train(store, args.annotation, list(range(args.seeds)), args.steps)
    batched = args.seeds * args.steps / batch_wall
    # The ceiling of any schedule of the batched run's work: every core busy all the time.
    ceiling = args.seeds * args.steps / (batch_cpu / cores) / solo
    print(f"{args.seeds} seeds: {args.seeds * args.steps:,} steps in {batch_wall:.0f} s, {batched:,.0f} steps/s "
          f"({batched / solo:.2f}x solo), {batch_cpu / batch_wall:.2f} cores busy; with all {cores} cores busy "
          f"throughout, the same work would give at most {ceiling:.2f}x", flush=True)
    # the profile is a run of its own: cProfile's per-call cost would slow the timed one
    _, profiled_wall, _, profiler = train(store, args.annotation, list(range(args.seeds)), args.profile_steps,
                                          profile=True)
    parts = breakdown(profiler, profiled_wall)
    for name, fraction in parts.items():
        print(f"  {name}: {fraction:.1%}")
    record = {
        "benchmark": "many_seeds", "annotation": args.annotation, "steps_per_seed": args.steps, "seeds": args.seeds,
        "machine": {"platform": platform.platform(), "python": platform.python_version(), "cores": os.cpu_count()},
        "raw_mj_step_steps_per_s": round(raw), "batched_stepping_steps_per_s": round(stepped),
        "stepping_over_raw": round(stepped / raw, 3),
        "solo_wall_s": round(solo_wall, 1), "solo_steps_per_s": round(solo),
        "solo_cores_busy": round(solo_cpu / solo_wall, 2),
        "batched_wall_s": round(batch_wall, 1), "batched_steps_per_s": round(batched),
        "batched_over_solo": round(batched / solo, 2), "batched_cores_busy": round(batch_cpu / batch_wall, 2),
        "batched_over_solo_ceiling_all_cores_busy": round(ceiling, 2), "batched_time_split": parts,
        "final_returns": {r.artifact.config["seed"]: r.artifact.metrics.final_return_mean for r in results
                          if not isinstance(r, Exception)},
    }
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
