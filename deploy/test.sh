#!/usr/bin/env bash
# The test command: installs what is missing, builds, runs every ctest.
# Shared scenes come from SRDH_SCENES (default: ../shared/scenes beside the checkout).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
export SRDH_SCENES="${SRDH_SCENES:-$root/../shared/scenes}"
"$root/deploy/install-deps.sh"
"$root/deploy/install-go-tools.sh"
"$root/deploy/build.sh"
cd "$root/build"
ctest --output-on-failure -j "$(nproc)" --timeout 900
