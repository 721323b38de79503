#!/usr/bin/env bash
# A Python virtual environment in ./.venv with grpcio, grpcio-tools, numpy and pytest (Debian's
# python3 has no grpcio), kubernetes-validate (the manifests' offline schema check), the
# package's build requirements (scikit-build-core, nanobind), and the project's own package
# (client/python, imported as `srdh`, with its native extension srdh._native built by CMake from
# this checkout), reinstalled each run so that it matches the checkout, with its mitsuba extra
# (Mitsuba 3, and Debian's libllvm19 for Dr.Jit). Skips what is there. The package is built
# without build isolation, in its persistent build directory (build-python/ at the top), through
# ccache when there is one: a reinstall compiles only what changed. Needs the C++ dependencies of
# deploy/install-deps.sh (Embree, TBB, abseil, ...; not gRPC's C++ side).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"
pip=("$venv/bin/pip" install -q --disable-pip-version-check)
if ! { [[ -x $venv/bin/python ]] && "$venv/bin/python" -c "import grpc, grpc_tools, numpy, pytest, kubernetes_validate" 2>/dev/null; }; then
  command -v python3 >/dev/null || { sudo=""; [[ $(id -u) -eq 0 ]] || sudo="sudo"; $sudo apt-get install -y -qq python3 python3-venv; }
  python3 -m venv "$venv" 2>/dev/null || {
    sudo=""; [[ $(id -u) -eq 0 ]] || sudo="sudo"
    $sudo apt-get install -y -qq --no-install-recommends python3-venv && python3 -m venv "$venv"
  }
  "${pip[@]}" grpcio==1.85.1 grpcio-tools==1.85.1 numpy pytest kubernetes-validate==1.37.0
  echo "install-python: installed grpcio, grpcio-tools, numpy, pytest and kubernetes-validate into .venv"
fi
if ! "$venv/bin/python" -c "import scikit_build_core, nanobind" 2>/dev/null; then
  "${pip[@]}" "scikit-build-core>=0.10" "nanobind>=2.0"
  echo "install-python: installed scikit-build-core and nanobind (the package's build requirements) into .venv"
fi
# The package, its extension compiled and its stubs generated from proto/ at build time, with
# the venv's own build requirements (stable paths: the build directory stays incremental).
if command -v ccache >/dev/null; then export CCACHE_BASEDIR="${CCACHE_BASEDIR:-$root}"; fi
export CMAKE_BUILD_PARALLEL_LEVEL="${CMAKE_BUILD_PARALLEL_LEVEL:-$(nproc)}"
build=("${pip[@]}" --no-build-isolation)
"${build[@]}" --force-reinstall --no-deps "$root/client/python"
echo "install-python: installed the srdh package (client/python) into .venv"
# The package's mitsuba extra (srdh.mitsuba and its tests, which skip without it). Dr.Jit's LLVM
# backend loads the newest libLLVM it finds; Debian 12's LLVM 14 and 15 cannot compile the
# fminimum/fmaximum its kernels use (LLVM ERROR: Cannot select), so LLVM 19 is added beside them.
if ! "$venv/bin/python" -c "import mitsuba, drjit" 2>/dev/null; then
  "${build[@]}" "$root/client/python[mitsuba]"
  echo "install-python: installed the package's mitsuba extra into .venv"
fi
if ! compgen -G "/usr/lib/*/libLLVM-1[7-9].so*" >/dev/null && ! compgen -G "/usr/lib/*/libLLVM-[2-9][0-9].so*" >/dev/null; then
  if command -v apt-get >/dev/null; then
    sudo=""; [[ $(id -u) -eq 0 ]] || sudo="sudo"
    $sudo apt-get install -y -qq --no-install-recommends libllvm19 >/dev/null
    echo "install-python: installed libllvm19 (Dr.Jit's LLVM backend, for Mitsuba's llvm variants)"
  else
    echo "install-python: no libLLVM 17 or newer found; Mitsuba's llvm variants may fail to compile (install one)"
  fi
fi
