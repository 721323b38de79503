#!/usr/bin/env bash
# The browser test's tooling: playwright-core from the npm registry into tests/browser/
# (pinned in its package-lock.json; it drives Debian's chromium, which install-deps.sh brings).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
command -v npm >/dev/null || { echo "install-browser-tests: npm missing (apt-get install nodejs npm)" >&2; exit 1; }
major=$(node -p 'process.versions.node.split(".")[0]')
((major >= 20)) || { echo "install-browser-tests: Node.js $(node -v) is too old for playwright-core (needs 20 or newer)" >&2; exit 1; }
cd "$root/tests/browser"
want=$(sed -n 's/.*"playwright-core": "\(.*\)".*/\1/p' package.json | head -1)
have=""
[[ -f node_modules/playwright-core/package.json ]] && have=$(sed -n 's/^  "version": "\(.*\)",$/\1/p' node_modules/playwright-core/package.json | head -1)
if [[ -n $want && $want == "$have" ]]; then
  echo "install-browser-tests: playwright-core $have present"
  exit 0
fi
npm ci --no-audit --no-fund --loglevel=error
