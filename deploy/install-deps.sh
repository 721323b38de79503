#!/usr/bin/env bash
# Installs the Debian 12 packages srdh builds against (listed below), only those
# missing. Uses sudo when not root.
set -euo pipefail
packages=(cmake ninja-build pkg-config g++ ccache
  libembree-dev libtbb-dev libopenimageio-dev openimageio-tools
  libtinygltf-dev nlohmann-json3-dev libstb-dev libtinyobjloader-dev
  libgrpc++-dev libgrpc-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler grpc-proto
  libgtest-dev libgmock-dev libbenchmark-dev libabsl-dev
  libspdlog-dev libcli11-dev prometheus-cpp-dev zlib1g-dev openssl libssl-dev
  clang libclang-rt-14-dev
  chromium prometheus)  # tests: the dashboard in chromium (driven from Node.js 20 and npm), a real Prometheus
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]} == 0)); then
  echo "install-deps: all ${#packages[@]} packages present"
  exit 0
fi
echo "install-deps: installing ${#missing[@]} missing packages: ${missing[*]}"
sudo=""
[[ $(id -u) -eq 0 ]] || sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
