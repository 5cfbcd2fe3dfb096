#!/usr/bin/env bash
# The whole test suite from a fresh clone: set-up, then every crate's tests and the end-to-end
# tests in tests/. Extra arguments go to `cargo test`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
# Checks that depend on the machine run for sure where it can run them: h5py reading the cache,
# and a real full disk (a tmpfs mount, root only). Elsewhere those tests say they were skipped.
if python3 -c "import h5py" >/dev/null 2>&1; then export UNIHAND_REQUIRE_H5PY=1; fi
if [[ "$(id -u)" -eq 0 ]]; then export UNIHAND_REQUIRE_MOUNT=1; fi
cargo test --workspace --locked --no-fail-fast "$@"
