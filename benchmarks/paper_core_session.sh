#!/usr/bin/env bash
# Issue 32: one working session's share of paper-core (benchmarks/sweeps/paper-core.toml, ~42 hours of
# training on the 2-core machine) where the store does not outlive the session: unpack what earlier
# sessions finished (benchmarks/packs/paper-core, in git), train what fits in HOURS in rows of at most
# ROW_MEMBERS members, pack what finished, and write the report as it stands ("k of n tasks done").
# Then commit benchmarks/packs/paper-core and docs/reports/paper-core.
#
#   benchmarks/paper_core_session.sh 2.0          # hours of training to start; the rest waits
#   ROW_MEMBERS=15 STORE=/work/bench/store benchmarks/paper_core_session.sh 1.5
set -euo pipefail
cd "$(dirname "$0")/.."
hours=${1:-2.0}
store=${STORE:-/work/bench/store}
pack=benchmarks/packs/paper-core
report=docs/reports/paper-core
vpil=".venv/bin/vpil --store $store"
echo "== $(date -u +%FT%TZ) unpack"
if [ -f "$pack/pack.json" ]; then $vpil unpack "$pack"; fi
echo "== $(date -u +%FT%TZ) sweep (--hours $hours)"
status=0
# --amend: the spec in git may have moved on from the packed one where nothing finished changes (vpil sweep --help)
$vpil sweep benchmarks/sweeps/paper-core.toml --amend --row-members "${ROW_MEMBERS:-10}" --hours "$hours" || status=$?
echo "== $(date -u +%FT%TZ) sweep exit $status; pack"
for sweep in "$store"/sweeps/paper-core*; do  # paper-core and its skyline checks: their cells are paper-core's
  $vpil pack "$(basename "$sweep")" "$pack"
done
echo "== $(date -u +%FT%TZ) report"
rm -rf "$report.new"
$vpil report paper-core --out "$report.new"
rm -rf "$report" && mv "$report.new" "$report"
du -sh "$pack"
echo "== $(date -u +%FT%TZ) done"
exit "$status"
