#!/usr/bin/env bash
# The test command, in two tiers (deploy/test.sh --help says what each runs):
#   deploy/test.sh          the quick tier: installs what is missing, builds (Release, ccache when
#                           present), runs every ctest entry that needs no second build
#   deploy/test.sh --full   the quick tier, then the ctest entries that build a second project
#                           and the fuzz, TSan and fault campaigns' smokes; what .ci/run runs
# The tests that need the third-party scenes run when SRDH_SCENES names their directory, and
# skip (saying so) otherwise; everything else runs on the bundled generated scenes.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"

# ctest entries that build another project themselves; they run in --full only.
#   consumer_test: installs the client and builds tests/consumer against it (CMake and pkg-config)
second_build='^(consumer_test)$'

usage() {
  cat <<EOF
Usage: deploy/test.sh [--full]

  (no option)  The quick tier, for a newcomer (about 10 minutes on two cores from a fresh
               clone with nothing compiled, ctest 3 of them with the shared scenes; ccache
               makes the later builds short):
                 - installs what is missing: deploy/install-deps.sh (Debian packages, ccache
                   among them), install-go-tools.sh, install-python.sh, install-browser-tests.sh
                 - builds into build/ without the benchmarks (deploy/build.sh
                   --no-benchmarks: Release, Ninja, ccache when present)
                 - runs every ctest entry of that build except those that build a second
                   project: ctest -E '$second_build'

  --full       Everything, what .ci/run runs: the quick tier, with the benchmarks built
               too (deploy/build.sh), then
                 - the ctest entries left out above: ctest -R '$second_build'
                 - deploy/fuzz.sh 20          every libFuzzer target 20 s, ASan + UBSan (build-fuzz/)
                 - deploy/sanitize.sh --tsan  concurrency_test, ray_io_test and local_tracer_test under TSan (build-tsan/)
                 - deploy/faults.sh 3         kill -9 mid-operation, 3 tries each; a full disk

  -h, --help   Prints this.

SRDH_SCENES names the directory of the third-party scenes; without it the tests that need
them skip, saying so.
EOF
}

full=0
for arg in "$@"; do
  case $arg in
    --full) full=1 ;;
    -h|--help) usage; exit 0 ;;
    *) echo "test.sh: unknown argument '$arg'" >&2; usage >&2; exit 2 ;;
  esac
done

"$root/deploy/install-deps.sh"
"$root/deploy/install-go-tools.sh"
"$root/deploy/install-python.sh"
"$root/deploy/install-browser-tests.sh"
if ((full)); then "$root/deploy/build.sh"; else "$root/deploy/build.sh" --no-benchmarks; fi
(cd "$root/build" && ctest --output-on-failure -j "$(nproc)" --timeout 900 -E "$second_build")
if ((!full)); then
  echo "test.sh: the quick tier passed; deploy/test.sh --full adds $second_build and the fuzz, TSan and fault smokes"
  exit 0
fi
(cd "$root/build" && ctest --output-on-failure -j "$(nproc)" --timeout 900 --no-tests=error -R "$second_build")
# Smokes of the campaigns (full runs and their figures: tests/bench/RESULTS.md):
"$root/deploy/fuzz.sh" 20              # every libFuzzer target, 20 s each, ASan + UBSan
"$root/deploy/sanitize.sh" --tsan      # the store, rebuilds, stats and snapshot swap under TSan
"$root/deploy/faults.sh" 3             # kill -9 mid-operation, 3 tries each; a full disk
echo "test.sh --full: passed"
