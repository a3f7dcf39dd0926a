#!/usr/bin/env bash
# Create .venv and install vpil into it; idempotent. Usage: scripts/setup.sh [test|bench]
#
# torch is installed first and pinned to 2.13.0: where a CPU build of that version is
# at hand (as on our CI machines) pip takes it instead of downloading a multi-GB CUDA
# build; elsewhere pip fetches 2.13.0 from PyPI as usual. The project itself accepts any
# torch >= 2.2, so an existing torch in the environment is kept.
#
# `test` also installs Debian's chromium where apt can (as root), for the browser test of the
# HTML report (Playwright drives it; Playwright's own browser download is not used).
set -euo pipefail
cd "$(dirname "$0")/.."
extra="${1:-}"
python3 -m venv .venv
. .venv/bin/activate
python -m pip install --quiet --upgrade pip
python -c "import torch" 2>/dev/null || python -m pip install --quiet "torch==2.13.0"
# the pinned versions (scripts/constraints.txt): what the shipped demonstrators were measured with
if [ -n "$extra" ]; then
  python -m pip install --quiet -c scripts/constraints.txt -e ".[$extra]"
else
  python -m pip install --quiet -c scripts/constraints.txt -e .
fi
if [ "$extra" = "test" ] && ! command -v chromium >/dev/null && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  apt-get install -y -qq chromium >/dev/null || echo "setup: could not install chromium; the browser test will say so"
fi
