#!/usr/bin/env bash
# Train the demonstrators that ship with vpil (vpil_data/builtin/), one env after another,
# into the store $STORE (default /work/bench/store). Resumable through the store: a rerun
# skips every env whose artifact exists (same config, same fingerprint) and trains the rest.
# Usage: benchmarks/builtin_demonstrators.sh [ENV ...]   (default: all four)
#
# Budgets: enough ARS steps to pass the paper's Table-1 expert; checkpoints dense enough
# that the learning phase (where the non-expert tiers come from) holds several of them.
# Swimmer's learner finds its best policy within ~100k steps, so it trains for no more.
set -euo pipefail
cd "$(dirname "$0")/.."
store="${STORE:-/work/bench/store}"
declare -A steps=([HalfCheetah-v5]=4000000 [Hopper-v5]=10000000 [Walker2d-v5]=20000000 [Swimmer-v5]=100000)
declare -A checkpoints=([HalfCheetah-v5]=100 [Hopper-v5]=200 [Walker2d-v5]=200 [Swimmer-v5]=100)
for env in ${@:-HalfCheetah-v5 Hopper-v5 Walker2d-v5 Swimmer-v5}; do
  name="builtin-$(echo "${env%-v*}" | tr '[:upper:]' '[:lower:]')"
  echo "== $env as $name $(date -u +%FT%TZ)"
  .venv/bin/vpil --store "$store" demonstrators train --env "$env" --algo ars --steps "${steps[$env]}" \
    --checkpoints "${checkpoints[$env]}" --eval-episodes 50 --name "$name"
done
