# Shared by the load and fault campaigns: a release srdh-server on loopback (start_server and
# stop_server, from tests/fixtures/server.sh), its RSS, and the rays and answers the campaigns
# compare. Source it; it needs $root and $work set.
bin="$root/build"
# Private copies of the binaries: a rebuild while a campaign runs must not swap them under it.
mkdir -p "$work/bin"
cp "$bin/server/srdh-server" "$bin/server/srdh-tool" "$bin/client/srdh" "$work/bin/"
server_bin="$work/bin/srdh-server"
srdh="$work/bin/srdh"
tool="$work/bin/srdh-tool"
source "$root/tests/fixtures/server.sh"

rss_mib() {  # pid
  awk '/^VmRSS:/ {printf "%.1f", $2 / 1024}' "/proc/$1/status" 2>/dev/null || echo 0
}

# The first N rays of a view of a scene (N = 4096 by default).
view_rays() {  # scene out [n] [seed]
  "$tool" -q rays "$1" --view "$1/view.json" --res 128 --out "$2.all" --seed "${4:-1}"
  head -c $((${3:-4096} * 32)) "$2.all" >"$2"
  rm -f "$2.all"
}

# A ghz call-data file: one Occluded request of the rays in a .rays file (bytes as base64).
ghz_request() {  # scene-id rays-file tree out.json
  python3 - "$2" "$1" "$3" >"$4" <<'PY'
import base64, json, sys
print(json.dumps({"scene_id": sys.argv[2], "rays": base64.b64encode(open(sys.argv[1], "rb").read()).decode(), "tree": sys.argv[3]}))
PY
}
