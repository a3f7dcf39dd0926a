#!/usr/bin/env bash
# Train the demonstrators that ship with vpil (vpil_data/builtin/), one env after another,
# into the store $STORE (default /work/bench/store). Resumable through the store: a rerun
# skips every env whose artifact exists (same config, same fingerprint) and trains the rest.
# Usage: benchmarks/builtin_demonstrators.sh [ENV ...]   (default: all four)
set -euo pipefail
cd "$(dirname "$0")/.."
store="${STORE:-/work/bench/store}"
declare -A steps=([Swimmer-v5]=1000000 [HalfCheetah-v5]=4000000 [Hopper-v5]=10000000 [Walker2d-v5]=20000000)
for env in "${@:-Swimmer-v5 HalfCheetah-v5 Hopper-v5 Walker2d-v5}"; do
  for e in $env; do
    name="builtin-$(echo "${e%-v*}" | tr '[:upper:]' '[:lower:]')"
    echo "== $e as $name $(date -u +%FT%TZ)"
    .venv/bin/vpil --store "$store" demonstrators train --env "$e" --algo ars --steps "${steps[$e]}" \
      --checkpoints 100 --eval-episodes 50 --name "$name"
  done
done
