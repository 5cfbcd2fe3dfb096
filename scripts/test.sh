#!/usr/bin/env bash
# The whole test suite from a fresh clone: set-up, then every crate's tests and the end-to-end
# tests in tests/. Extra arguments go to `cargo test`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
cargo test --workspace --locked --no-fail-fast "$@"
