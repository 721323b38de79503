#!/usr/bin/env bash
# Faults: kill -9 at a random point of an upload, a SubmitRays, a rebuild and a delete, TRIES
# times each (default 100), against a release srdh-server on loopback. After every restart,
# each stored scene must be whole (its answers equal to those srdh-tool computes locally from
# the same files, on the SAH tree and on TREE_AUTO) or absent, and the scene that no
# operation touches must always be there. Then a full disk: a 2100 KiB tmpfs as the data
# directory (in a private mount namespace) must give clear errors and lose nothing.
#   deploy/faults.sh [TRIES]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
tries="${1:-100}"
"$root/deploy/install-deps.sh" >/dev/null
"$root/deploy/build.sh" >/dev/null
work="$root/build/faults"
rm -rf "$work" && mkdir -p "$work"
source "$root/tests/load/lib.sh"
A="$bin/bundled-scenes/room"       # stored before every try; never the target of an operation
B="$bin/bundled-scenes/courtyard"  # uploaded or deleted by the operations
view_rays "$A" "$work/a.rays" 4096
view_rays "$B" "$work/b.rays" 4096
"$tool" -q trace "$A" --rays "$work/a.rays" --out "$work/a.occ"
"$tool" -q trace "$B" --rays "$work/b.rays" --out "$work/b.occ"
"$tool" -q rays "$A" --view "$A/view.json" --res 192 --out "$work/train.rays" --seed 9
data="$work/data"
start_server "$data" --auto-rebuild false
id_a=$("$srdh" upload "$A" | tail -n 1)
id_b=$("$srdh" upload "$B" | tail -n 1)
"$srdh" delete "$id_b" >/dev/null
stop_server
failures=0
fail() { echo "FAIL ($op try $try): $*"; failures=$((failures + 1)); }

check() {  # every scene whole or absent; A always present
  local ids
  ids=$("$srdh" scenes) || { fail "scenes: server not answering"; return; }
  grep -qx "$id_a" <<<"$ids" || fail "scene A lost"
  for id in $ids; do
    local rays expect
    if [[ $id == "$id_a" ]]; then rays=$work/a.rays expect=$work/a.occ
    elif [[ $id == "$id_b" ]]; then rays=$work/b.rays expect=$work/b.occ
    else fail "unknown scene $id"; continue; fi
    for tree in sah auto; do
      "$srdh" query "$id" --rays "$rays" --out "$work/got.occ" --tree "$tree" >/dev/null 2>"$work/query.err" \
        || { fail "query $id --tree $tree: $(cat "$work/query.err")"; continue; }
      cmp -s "$work/got.occ" "$expect" || fail "scene $id answers differ from srdh-tool's (tree $tree)"
    done
  done
}

for op in upload rays rebuild delete; do
  for try in $(seq "$tries"); do
    start_server "$data" --auto-rebuild false
    if [[ $op == delete ]] && ! "$srdh" scenes | grep -qx "$id_b"; then "$srdh" upload "$B" >/dev/null; fi
    if [[ $op == upload ]] && "$srdh" scenes | grep -qx "$id_b"; then "$srdh" delete "$id_b" >/dev/null; fi
    case $op in
      upload) "$srdh" upload "$B" >/dev/null 2>&1 & ;;
      rays) "$srdh" rays submit "$id_a" --rays "$work/train.rays" >/dev/null 2>&1 & ;;
      rebuild) { "$srdh" rays submit "$id_a" --rays "$work/train.rays" && "$srdh" rebuild "$id_a" --wait; } >/dev/null 2>&1 & ;;
      delete) "$srdh" delete "$id_b" >/dev/null 2>&1 & ;;
    esac
    op_pid=$!
    sleep "0.$(printf '%03d' $((RANDOM % 300)))"
    kill -9 "$server_pid"
    wait "$server_pid" 2>/dev/null || true
    wait "$op_pid" 2>/dev/null || true
    start_server "$data" --auto-rebuild false
    check
    stop_server
  done
  echo "faults: kill -9 during $op: $tries tries, failures so far: $failures"
done

# A full disk. The data directory is a 2100 KiB tmpfs in a private mount namespace (unshare -m;
# -r maps us to root there when we are not).
cat >"$work/full.sh" <<'INNER'
set -euo pipefail
source "$root/tests/load/lib.sh"
mkdir -p "$work/full"
mount -t tmpfs -o size=2100k tmpfs "$work/full"
start_server "$work/full/data" --auto-rebuild false --sample-traffic 0  # the ray set is what was submitted
id=$("$srdh" upload "$A" | tail -n 1)
"$srdh" rays submit "$id" --rays "$work/a.rays" >/dev/null
python3 -c "
import random, struct
random.seed(1)
with open('$work/big.obj', 'w') as f:
    for i in range(120000): f.write('v %f %f %f\n' % (random.random(), random.random(), random.random()))
    for i in range(1, 120000, 3): f.write('f %d %d %d\n' % (i, i + 1, i + 2))
"
if "$srdh" upload "$work/big.obj" >"$work/full.out" 2>&1; then echo "FAIL: an upload larger than the disk succeeded"; exit 1; fi
grep -q "RESOURCE_EXHAUSTED" "$work/full.out" && grep -q "full" "$work/full.out" || { echo "FAIL: unclear error: $(cat "$work/full.out")"; exit 1; }
grep -q "big.obj" "$work/full.out" || { echo "FAIL: the error does not name the file: $(cat "$work/full.out")"; exit 1; }
echo "full disk: upload refused: $(tail -n 1 "$work/full.out")"
"$tool" -q rays "$A" --view "$A/view.json" --res 384 --out "$work/many.rays"
if "$srdh" rays submit "$id" --rays "$work/many.rays" >"$work/full.out" 2>&1; then echo "FAIL: a ray set larger than the disk was stored"; exit 1; fi
grep -q "RESOURCE_EXHAUSTED" "$work/full.out" && grep -q "full" "$work/full.out" || { echo "FAIL: unclear error: $(cat "$work/full.out")"; exit 1; }
echo "full disk: rays refused: $(tail -n 1 "$work/full.out")"
"$srdh" scene "$id" | grep -q "ray set 4096," || { echo "FAIL: the ray set changed on a full disk: $("$srdh" scene "$id")"; exit 1; }
"$srdh" query "$id" --rays "$work/a.rays" --out "$work/got.occ" --tree sah >/dev/null
cmp -s "$work/got.occ" "$work/a.occ" || { echo "FAIL: answers changed on a full disk"; exit 1; }
stop_server
start_server "$work/full/data" --auto-rebuild false --sample-traffic 0  # the ray set is what was submitted
"$srdh" scenes | grep -qx "$id" || { echo "FAIL: the stored scene was lost"; exit 1; }
"$srdh" scene "$id" | grep -q "ray set 4096," || { echo "FAIL: the ray set was lost: $("$srdh" scene "$id")"; exit 1; }
"$srdh" query "$id" --rays "$work/a.rays" --out "$work/got.occ" --tree sah >/dev/null
cmp -s "$work/got.occ" "$work/a.occ" || { echo "FAIL: answers changed after a restart on a full disk"; exit 1; }
stop_server
echo "full disk: nothing stored was lost"
INNER
export root work A
if ! unshare -rm true 2>/dev/null; then
  echo "faults: full-disk check skipped: this machine gives no private mount namespace (unshare -rm)"
elif ! unshare -rm bash "$work/full.sh"; then
  failures=$((failures + 1))
fi
echo "faults: $failures failures"
((failures == 0))
