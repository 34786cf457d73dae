#!/usr/bin/env bash
# The project's one test command: the set-up it needs (scripts/setup.sh and, for the field
# page's browser test, scripts/setup_browser.sh; both idempotent, seconds when done),
# then every unit and end-to-end test in release mode (the networks and GEMM kernels are
# far too slow unoptimised). Needs ../shared beside the checkout. setup.sh builds the
# binaries that the end-to-end tests in tests/ run. Arguments go to `cargo test`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
# The two set-ups share nothing: the browser's runs beside the main one.
browser_log="$(mktemp)"
trap 'rm -f "$browser_log"' EXIT
scripts/setup_browser.sh > "$browser_log" 2>&1 &
browser=$!
scripts/setup.sh
if ! wait "$browser"; then
  cat "$browser_log" >&2
  echo "test: scripts/setup_browser.sh failed (the field page's browser test needs it)" >&2
  exit 1
fi
cat "$browser_log"
cargo test --release --workspace "$@"
