"""A demonstrators artifact's tiers in both action modes, on the stage's own evaluation seeds.

    python benchmarks/tier_modes.py --demonstrators hopper2@1 --store /work/bench/store

The demonstrators stage measures both modes itself now; this re-measures an artifact made
before it did (same seeds and action seeds as the stage, so the configured mode's numbers
come out as the artifact holds them) and prints the Table-1 rows of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.rl.rollout import evaluate
from vpil_data.rl.vec_env import VecEnv
from vpil_data.stages import demonstrators
from vpil_data.kinds import Demonstrators


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demonstrators", required=True)
    parser.add_argument("--store", default="vpil-store")
    args = parser.parse_args()
    artifact = Demonstrators.resolve(Store(args.store), args.demonstrators)
    config = artifact.config
    spec = demonstrators.DemonstratorsConfig(env_id=config["env_id"], env_kwargs=tuple(config["env_kwargs"])).env
    eval_seed = int(np.random.SeedSequence(config["seed"]).spawn(3)[2].generate_state(1)[0])  # the stage's stream
    seeds = np.random.default_rng(eval_seed).integers(0, 2**31 - 1, config["eval_episodes"])
    print("| tier | stored (configured mode) | sampled actions | mean action | mean length, sampled | mean length, mean action |")
    print("|---|---|---|---|---|---|")
    with VecEnv(spec, 8) as envs:
        for k, tier in enumerate(Demonstrators.of(artifact).tiers()):
            policy = Demonstrators.of(artifact).policy(tier["tier"])
            cells = []
            for deterministic in (False, True):
                returns, lengths = evaluate(policy, spec, seeds, deterministic=deterministic,
                                            action_seed=eval_seed + k, envs=envs)
                cells.append((f"{returns.mean():,.0f} ± {returns.std():,.0f}", f"{lengths.mean():.0f}"))
            print(f"| {tier['tier']} | {tier['return_mean']:,.0f} ± {tier['return_std']:,.0f} | {cells[0][0]} | "
                  f"{cells[1][0]} | {cells[0][1]} | {cells[1][1]} |")


if __name__ == "__main__":
    main()
