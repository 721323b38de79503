#!/usr/bin/env bash
# A/B of two srdh-server binaries on the same machine, alternating (so that drift in the
# machine's speed hits both alike): each round starts A, then B, on a fresh data directory,
# uploads SCENE, and drives Occluded with ghz (4096-ray TREE_AUTO batches, 4 connections,
# SECONDS s). Prints M rays/s per run.
#   tests/bench/ab_servers.sh A_BIN B_BIN [SCENE_DIR] [ROUNDS] [SECONDS]
# Needs the build (build/client/srdh, build/server/srdh-tool) and .tools/ghz
# (deploy/install-go-tools.sh).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
a=$1 b=$2 scene=${3:-$root/build/bundled-scenes/room} rounds=${4:-3} seconds=${5:-6}
work=$(mktemp -d)
source "$root/tests/fixtures/server.sh"
trap 'stop_server; rm -rf "$work"' EXIT
"$root/build/server/srdh-tool" -q rays "$scene" --view "$scene/view.json" --res 64 --out "$work/all.rays"
head -c $((4096 * 32)) "$work/all.rays" >"$work/batch.rays"
for round in $(seq "$rounds"); do
  for which in A B; do
    server_bin=$([[ $which == A ]] && echo "$a" || echo "$b")
    rm -rf "$work/data" "$work/server.log"
    start_server "$work/data" --auto-rebuild false
    addr=$SRDH_SERVER
    id=$("$root/build/client/srdh" --server "$addr" upload "$scene" | tail -n 1)
    python3 -c "import base64, json, sys; print(json.dumps({'scene_id': sys.argv[1], 'tree': 'TREE_AUTO',
      'rays': base64.b64encode(open(sys.argv[2], 'rb').read()).decode()}))" "$id" "$work/batch.rays" >"$work/req.json"
    "$root/.tools/ghz" --insecure --proto "$root/proto/srdh/v1/srdh.proto" --import-paths "$root/proto" --call srdh.v1.Srdh.Occluded \
      -D "$work/req.json" --connections 4 --concurrency 4 --duration "${seconds}s" --max-recv-message-size 64MB \
      --max-send-message-size 64MB --format json -o "$work/ghz.json" "$addr" >/dev/null 2>&1 || true
    python3 -c "import json, sys; r = json.load(open(sys.argv[1])); print(f'round {sys.argv[2]} {sys.argv[3]}: {r[\"rps\"] * 4096 / 1e6:.2f} M rays/s')" \
      "$work/ghz.json" "$round" "$which"
    stop_server
  done
done
