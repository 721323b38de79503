#!/usr/bin/env bash
# Configures and builds srdh (Release, Ninja) into ./build. With ccache on the PATH
# (deploy/install-deps.sh installs it) every compile goes through it, with the checkout as its
# base directory, so a rebuild, or a fresh clone elsewhere on the same machine, reuses the
# objects already compiled; without it the launcher is cleared.
#   deploy/build.sh                  everything, the benchmarks of tests/bench among them
#   deploy/build.sh --no-benchmarks  without the benchmarks (what the quick test tier builds)
set -euo pipefail
cd "$(dirname "$0")/.."
benchmarks=ON
for arg in "$@"; do
  case $arg in
    --no-benchmarks) benchmarks=OFF ;;
    -h|--help) sed -n '2,7p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "build.sh: unknown argument '$arg' (--no-benchmarks, --help)" >&2; exit 2 ;;
  esac
done
launcher=""
if command -v ccache >/dev/null; then
  launcher=ccache
  export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$(pwd)}"
fi
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_CXX_COMPILER_LAUNCHER="$launcher" -DSRDH_BENCHMARKS=$benchmarks >/dev/null
cmake --build build -j "$(nproc)"
