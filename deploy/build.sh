#!/usr/bin/env bash
# Configures and builds srdh (Release, Ninja) into ./build. With ccache on the PATH
# (deploy/install-deps.sh installs it) every compile goes through it, with the checkout as its
# base directory, so a rebuild, or a fresh clone elsewhere on the same machine, reuses the
# objects already compiled; without it the launcher is cleared.
set -euo pipefail
cd "$(dirname "$0")/.."
launcher=""
if command -v ccache >/dev/null; then
  launcher=ccache
  export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$(pwd)}"
fi
cmake -S . -B build -G Ninja -DCMAKE_BUILD_TYPE=Release -DCMAKE_CXX_COMPILER_LAUNCHER="$launcher" >/dev/null
cmake --build build -j "$(nproc)"
