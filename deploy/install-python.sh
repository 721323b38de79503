#!/usr/bin/env bash
# A Python virtual environment in ./.venv with grpcio and grpcio-tools (STACK.md trap 13:
# Debian's python3 has no grpcio), for the Python client tests. Skips what is there.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/.venv"
if [[ -x $venv/bin/python ]] && "$venv/bin/python" -c "import grpc, grpc_tools" 2>/dev/null; then
  echo "install-python: .venv has grpcio and grpcio-tools"
  exit 0
fi
command -v python3 >/dev/null || { sudo=""; [[ $(id -u) -eq 0 ]] || sudo="sudo"; $sudo apt-get install -y -qq python3 python3-venv; }
python3 -m venv "$venv" 2>/dev/null || {
  sudo=""; [[ $(id -u) -eq 0 ]] || sudo="sudo"
  $sudo apt-get install -y -qq --no-install-recommends python3-venv && python3 -m venv "$venv"
}
"$venv/bin/pip" install -q --disable-pip-version-check grpcio==1.85.1 grpcio-tools==1.85.1
echo "install-python: installed grpcio and grpcio-tools into .venv"
