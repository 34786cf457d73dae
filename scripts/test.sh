#!/usr/bin/env bash
# The project's one test command: every unit and end-to-end test, in release mode
# (the networks and GEMM kernels are far too slow unoptimised). Needs ../shared beside
# the checkout and a finished scripts/setup.sh. The binaries are built first: the
# end-to-end tests in tests/ run them.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
cargo build --release --workspace --bins
exec cargo test --release --workspace "$@"
