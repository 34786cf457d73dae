#!/usr/bin/env bash
# The project's one test command: every unit and end-to-end test, in release mode
# (the networks and GEMM kernels are far too slow unoptimised). Needs ../shared beside
# the checkout and a finished scripts/setup.sh.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
exec cargo test --release --workspace "$@"
