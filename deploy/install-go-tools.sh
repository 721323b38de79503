#!/usr/bin/env bash
# grpcurl, grpc-health-probe and ghz (from the Go module proxy), and kustomize where kubectl is missing, into ./.tools, for the service tests and
# for poking a running server by hand. Skips what is already there.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
export GOBIN="$root/.tools"
mkdir -p "$GOBIN"
if ! command -v go >/dev/null; then
  sudo=""; [[ $(id -u) -eq 0 ]] || sudo="sudo"
  $sudo apt-get install -y -qq --no-install-recommends golang-go ca-certificates
fi
install() {  # name module@version [fallback version]
  [[ -x "$GOBIN/$1" ]] && return 0
  echo "install-go-tools: $2"
  go install "$2" || { [[ -n ${3:-} ]] && go install "$3"; }
}
install grpcurl github.com/fullstorydev/grpcurl/cmd/grpcurl@v1.9.3
install grpc-health-probe github.com/grpc-ecosystem/grpc-health-probe@v0.4.63
install ghz github.com/bojand/ghz/cmd/ghz@v0.120.0 github.com/bojand/ghz/cmd/ghz@v0.93.0
# The manifests' render check (tests/deploy) uses `kubectl kustomize`; without kubectl, kustomize.
command -v kubectl >/dev/null || install kustomize sigs.k8s.io/kustomize/kustomize/v5@v5.5.0
