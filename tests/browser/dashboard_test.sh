#!/usr/bin/env bash
# The dashboard end to end: a real srdh-server on loopback, the bundled room uploaded, queries
# on every tree and batch size, rays submitted and a rebuild started; then the page in Debian's
# chromium (tests/browser/dashboard.mjs), which must show the scene, GetStats' numbers, the
# rebuild reaching done and plots with points. Screenshots go to $SRDH_SCREENSHOTS (default:
# the build's tests/browser/). ctest runs this with the built binaries' paths in the env.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
: "${SRDH_SERVER_BIN:?}" "${SRDH_CLI:?}" "${SRDH_TOOL:?}" "${SRDH_BUNDLED_SCENES:?}"
chromium="${CHROMIUM:-/usr/bin/chromium}"
[[ -x $chromium ]] || { echo "dashboard_test: $chromium missing (deploy/install-deps.sh installs Debian's chromium)" >&2; exit 1; }
[[ -d $here/node_modules/playwright-core ]] || { echo "dashboard_test: run deploy/install-browser-tests.sh (playwright-core)" >&2; exit 1; }
work="$(mktemp -d)"
shots="${SRDH_SCREENSHOTS:-$work}"
mkdir -p "$shots"
source "$here/../fixtures/server.sh"
cleanup() { stop_server; wait 2>/dev/null; rm -rf "$work"; }
trap cleanup EXIT
start_server "$work/data" --metrics-listen 127.0.0.1:0 --auto-rebuild false --http-port-file "$work/http-port"
srv="--server $SRDH_SERVER"
url="http://127.0.0.1:$(cat "$work/http-port")/"
room="$SRDH_BUNDLED_SCENES/room"
id=$("$SRDH_CLI" $srv upload "$room" | tail -1)
"$SRDH_TOOL" -q rays "$room" --view "$room/view.json" --res 48 --out "$work/view.rays" >/dev/null
"$SRDH_TOOL" -q rays "$room" --view "$room/view.json" --res 16 --out "$work/train.rays" --seed 7 >/dev/null
for tree in sah embree auto; do
  "$SRDH_CLI" $srv query "$id" --rays "$work/view.rays" --out "$work/a.occ" --tree "$tree" --batch-rays 256 >/dev/null
  "$SRDH_CLI" $srv query "$id" --rays "$work/view.rays" --out "$work/a.occ" --tree "$tree" --batch-rays 4096 >/dev/null
done
"$SRDH_CLI" $srv query "$id" --rays "$work/view.rays" --out "$work/a.occ" --tree sah --layout binary >/dev/null
"$SRDH_CLI" $srv rays submit "$id" --rays "$work/train.rays" >/dev/null
"$SRDH_CLI" $srv rebuild "$id" >/dev/null   # not waited for: the page watches it finish
# The numbers the page must show: GetStats once the rebuild is done (no traffic after it).
for _ in $(seq 600); do
  "$SRDH_CLI" $srv stats "$id" --json >"$work/stats.json"
  grep -q '"PHASE_DONE"' "$work/stats.json" && break
  sleep 0.2
done
DASHBOARD_URL="$url" SCENE_ID="$id" STATS_JSON="$work/stats.json" SCREENSHOT="$shots/dashboard.png" CHROMIUM="$chromium" \
  node "$here/dashboard.mjs"
echo "dashboard_test: screenshots in $shots"
