#!/usr/bin/env bash
# The HTTP side (--metrics-listen) under slow and silent clients: a release srdh-server on
# loopback with a query token, over HTTP and then HTTPS, and tests/load/http_slow_clients.py
# timing a token-bearing GET /metrics under 200 idle connections, 8 tricklers (one header
# line every 4 s) and, over HTTPS, idle connections; then bodies announced as 8 GiB, with the
# server's RSS. Prints the generator's lines.
#   tests/load/http_slow_clients.sh [SAMPLES] [TIMEOUT_S]
# HTTP_SERVER_BIN names another srdh-server binary to measure (default: the build's).
set -euo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
work=$(mktemp -d /tmp/srdh-http-load-XXXXXX)
trap 'stop_server; rm -rf "$work"' EXIT
source "$root/tests/load/lib.sh"
[[ -n ${HTTP_SERVER_BIN:-} ]] && server_bin=$HTTP_SERVER_BIN
samples=${1:-7}
timeout=${2:-70}
gen="python3 $root/tests/load/http_slow_clients.py"
token=query-token-0123456789
echo "$token query" >"$work/tokens"
(cd "$work" && openssl req -x509 -newkey rsa:2048 -nodes -keyout key.pem -out cert.pem -days 2 -subj /CN=localhost \
  -addext subjectAltName=IP:127.0.0.1,DNS:localhost 2>/dev/null)

serve() {  # [flags...]
  rm -f "$work/http-port"
  start_server "$work/data" --auth-tokens "$work/tokens" --metrics-listen 127.0.0.1:0 --http-port-file "$work/http-port" "$@"
  http_port=$(cat "$work/http-port")
}

echo "# $("$server_bin" --version 2>/dev/null || basename "$server_bin"); $(lscpu | grep 'Model name' | sed 's/  */ /g'); $(date -u +%FT%TZ)"
serve
$gen --port "$http_port" --token "$token" --scenario idle --count 200 --samples "$samples" --timeout "$timeout"
$gen --port "$http_port" --token "$token" --scenario trickle --count 8 --interval 4 --samples "$samples" --timeout "$timeout" --hold 6
$gen --port "$http_port" --scenario bodies --pid "$server_pid"
stop_server
serve --tls-cert "$work/cert.pem" --tls-key "$work/key.pem"
$gen --port "$http_port" --token "$token" --tls --scenario idle --count 4 --samples "$samples" --timeout "$timeout"
$gen --port "$http_port" --token "$token" --tls --scenario idle --count 200 --samples "$samples" --timeout "$timeout"
$gen --port "$http_port" --token "$token" --tls --scenario tls-idle --count 200 --samples "$samples" --timeout "$timeout"
