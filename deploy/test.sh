#!/usr/bin/env bash
# The test command: installs what is missing, builds, runs every ctest, then short runs of the
# fuzz targets, the TSan tests and the fault campaign.
# The tests that need the third-party scenes run when SRDH_SCENES names their directory, and
# skip (saying so) otherwise; everything else runs on the bundled generated scenes.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
"$root/deploy/install-deps.sh"
"$root/deploy/install-go-tools.sh"
"$root/deploy/install-python.sh"
"$root/deploy/install-browser-tests.sh"
"$root/deploy/build.sh"
(cd "$root/build" && ctest --output-on-failure -j "$(nproc)" --timeout 900)
# Smokes of the campaigns (full runs and their figures: tests/bench/RESULTS.md):
"$root/deploy/fuzz.sh" 20              # every libFuzzer target, 20 s each, ASan + UBSan
"$root/deploy/sanitize.sh" --tsan      # the store, rebuilds, stats and snapshot swap under TSan
"$root/deploy/faults.sh" 3             # kill -9 mid-operation, 3 tries each; a full disk
