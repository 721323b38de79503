#!/usr/bin/env bash
# The main job on the bundled default scene: installs what is missing, builds, generates
# the bundled scenes, then shoots a 256x256 view's shadow rays at the room and answers
# them on our SAH traversal (every kernel) and on Embree.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
"$root/deploy/install-deps.sh"
"$root/deploy/build.sh"
tool="$root/build/server/srdh-tool"
scene="${1:-$root/build/bundled-scenes/room}"
out="$root/build/demo"
mkdir -p "$out"
echo "== scene"
"$tool" -q info "$scene"
echo "== shadow rays of the view"
"$tool" -q rays "$scene" --view "$scene/view.json" --res 256 --out "$out/view.rays"
for kernel in front-to-back back-to-front left right random; do
  printf '%-14s ' "$kernel"
  "$tool" -q trace "$scene" --rays "$out/view.rays" --out "$out/$kernel.occ" --kernel "$kernel" --stats-json "$out/$kernel.json"
done
printf '%-14s ' "embree"
"$tool" -q trace "$scene" --rays "$out/view.rays" --out "$out/embree.occ" --tree embree --stats-json "$out/embree.json"
cmp -s "$out/front-to-back.occ" "$out/embree.occ" && echo "answers: identical to Embree's" || { echo "answers differ from Embree's"; exit 1; }
echo "outputs in $out"
