#!/usr/bin/env bash
# What the field page's browser test needs (tests/tests/field_page.rs): Debian's Chromium,
# driven headless through the DevTools protocol by playwright-core (npm, pinned in
# tests/browser/package-lock.json; it downloads no browser of its own). Idempotent.
# Installing Chromium needs root (or sudo); nothing else of the toolkit needs it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

if ! command -v chromium > /dev/null; then
  echo "setup_browser: installing Debian's chromium"
  as_root=()
  [ "$(id -u)" = 0 ] || as_root=(sudo)
  "${as_root[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${as_root[@]}" apt-get install -y -qq --no-install-recommends chromium > /dev/null
fi
echo "setup_browser: $(chromium --version)"

if ! command -v npm > /dev/null; then
  echo "setup_browser: npm is missing: install Node.js (Debian: apt-get install nodejs npm)" >&2
  exit 1
fi
stamp="tests/browser/node_modules/.package-lock.sha256"
want="$(sha256sum tests/browser/package-lock.json | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  (cd tests/browser && npm ci --no-audit --no-fund --loglevel=error)
  echo "$want" > "$stamp"
fi
echo "setup_browser: playwright-core $(node -p "require('./tests/browser/node_modules/playwright-core/package.json').version")"
