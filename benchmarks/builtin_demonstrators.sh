#!/usr/bin/env bash
# Train the demonstrators that ship with vpil (vpil_data/builtin/), one env after another,
# into the store $STORE (default /work/bench/store). Resumable through the store: a rerun
# skips every env whose artifact exists (same config, same fingerprint) and trains the rest.
# Usage: benchmarks/builtin_demonstrators.sh [ENV ...]   (default: all four)
#
# Budgets: enough steps to pass the paper's Table-1 expert; checkpoints dense enough that
# the learning phase (where the non-expert tiers come from) holds several of them.
# Swimmer's learner finds its best policy within ~100k steps, so it trains for no more.
# ARS's linear policies are measured, and their pools collected, with the mean action
# (--deterministic), as the paper's DDPG demonstrators act: with sampled actions the
# Hopper expert falls in some episodes (3,364 ± 469 against 3,528 ± 4 with the mean
# action). HalfCheetah's linear policies flip over now and then even with the mean action
# (2,957 ± 1,948), so HalfCheetah trains with PPO, whose Gaussian policy it learns steadily.
# Walker2d: PPO seeds 0-4 were trained together (--seeds 0-4, otherwise this recipe) and the
# steadiest expert kept, seed 3 (5,100 ± 14 with the mean action; the others fell now and then
# or never walked); checkpoints are ranked by mean minus std (--expert-score steady), which
# punishes a gait that falls. See docs/benchmarks.md, Table 1.
set -euo pipefail
cd "$(dirname "$0")/.."
store="${STORE:-/work/bench/store}"
declare -A recipe=(
  [Hopper-v5]="--algo ars --steps 10000000 --checkpoints 200 --deterministic"
  [Walker2d-v5]="--algo ppo --seed 3 --steps 2000000 --checkpoints 50 --deterministic --expert-score steady"
  [Swimmer-v5]="--algo ars --steps 100000 --checkpoints 100 --deterministic"
  [HalfCheetah-v5]="--algo ppo --steps 2000000 --checkpoints 100"
)
for env in ${@:-Hopper-v5 Walker2d-v5 Swimmer-v5 HalfCheetah-v5}; do
  name="builtin-$(echo "${env%-v*}" | tr '[:upper:]' '[:lower:]')"
  echo "== $env as $name $(date -u +%FT%TZ)"
  # shellcheck disable=SC2086
  .venv/bin/vpil --store "$store" demonstrators train --env "$env" ${recipe[$env]} --eval-episodes 50 --name "$name"
done
