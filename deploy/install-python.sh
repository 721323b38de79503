#!/usr/bin/env bash
# A Python virtual environment in ./.venv with grpcio, grpcio-tools, numpy and pytest (Debian's
# python3 has no grpcio), kubernetes-validate (the manifests' offline schema check), and the
# project's own package (client/python, imported as `srdh`),
# reinstalled each run so that it matches the checkout, with its mitsuba extra (Mitsuba 3, and
# Debian's libllvm19 for Dr.Jit). Skips what is there.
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
# The package, its stubs generated from proto/ at build time.
"${pip[@]}" --force-reinstall --no-deps "$root/client/python"
echo "install-python: installed the srdh package (client/python) into .venv"
# The package's mitsuba extra (srdh.mitsuba and its tests, which skip without it). Dr.Jit's LLVM
# backend loads the newest libLLVM it finds; Debian 12's LLVM 14 and 15 cannot compile the
# fminimum/fmaximum its kernels use (LLVM ERROR: Cannot select), so LLVM 19 is added beside them.
if ! "$venv/bin/python" -c "import mitsuba, drjit" 2>/dev/null; then
  "${pip[@]}" "$root/client/python[mitsuba]"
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
