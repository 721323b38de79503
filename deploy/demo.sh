#!/usr/bin/env bash
# The main job on the bundled default scene: installs what is missing, builds, generates the
# bundled scenes, starts srdh-server on loopback, and runs the srdh client against it:
# upload the room, answer a 256x256 view's shadow rays on the SAH tree, send a 16x16
# pre-render's rays, rebuild the SRDH tree (binary and wide), answer with whichever tree the
# rebuild timed fastest, and show the statistics (which tree auto chose, and why).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
"$root/deploy/install-deps.sh"
"$root/deploy/build.sh"
bin="$root/build"
scene="${1:-$bin/bundled-scenes/room}"
out="$bin/demo"
rm -rf "$out" && mkdir -p "$out"

source "$root/tests/fixtures/server.sh"
server_bin="$bin/server/srdh-server" server_files="$out"
trap 'stop_server' EXIT
start_server "$out/data" --metrics-listen 127.0.0.1:0 --auto-rebuild false
echo "== srdh-server on $SRDH_SERVER (log: $out/server.log)"

srdh="$bin/client/srdh"
echo "== upload $scene"
# (Not `tee /dev/stderr`: when stderr is a file, tee opens it anew at offset 0 and truncates it.)
upload=$("$srdh" upload "$scene")
echo "$upload"
id=$(tail -n 1 <<<"$upload")
"$bin/server/srdh-tool" -q rays "$scene" --view "$scene/view.json" --res 256 --out "$out/view.rays"
"$bin/server/srdh-tool" -q rays "$scene" --view "$scene/view.json" --res 16 --out "$out/pre16.rays" --seed 7
echo "== query on the SAH tree"
"$srdh" query "$id" --rays "$out/view.rays" --out "$out/sah.occ" --tree sah
echo "== representative rays and a rebuild"
"$srdh" rays submit "$id" --rays "$out/pre16.rays"
"$srdh" rebuild "$id" --wait
echo "== query with tree auto (the tree the rebuild timed fastest), then the binary SRDH tree (its steps counted)"
"$srdh" query "$id" --rays "$out/view.rays" --out "$out/auto.occ" --tree auto
"$srdh" query "$id" --rays "$out/view.rays" --out "$out/srdh.occ" --tree srdh --layout binary
cmp -s "$out/srdh.occ" "$out/auto.occ" || { echo "answers differ between trees"; exit 1; }
"$srdh" query "$id" --rays "$out/view.rays" --out "$out/embree.occ" --tree embree
cmp -s "$out/auto.occ" "$out/embree.occ" && cmp -s "$out/sah.occ" "$out/embree.occ" \
  && echo "answers: identical on every tree" || { echo "answers differ between trees"; exit 1; }
echo "== statistics"
"$srdh" stats "$id"
echo "== a picture: srdh-render asks the service for every primary hit and shadow ray"
"$bin/client/srdh-render" "$scene" --res 256 --spp 8 --out "$out/render.png" --heatmap "$out/steps.png" -q
echo "image: $out/render.png (traversal steps per pixel: $out/steps.png)"
echo "outputs in $out"
