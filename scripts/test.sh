#!/usr/bin/env bash
# The whole test suite from a fresh clone: set-up, rustfmt and clippy, then every crate's tests
# and the end-to-end tests in tests/, then the parity tests once more against a golden set with
# other sizes (so that no test hides a size of the public set). Extra arguments go to the first `cargo test`.
# Verdicts do not depend on the thread count: `OMP_NUM_THREADS=1 bash scripts/test.sh` passes too.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
# The Python interop tests (h5py reads the cache, lmdb reads the export) run for sure: set-up
# installed their modules. A real full disk (a tmpfs mount) needs root; elsewhere that test says
# it was skipped.
export UNIHAND_REQUIRE_PYTHON=1
if [[ "$(id -u)" -eq 0 ]]; then export UNIHAND_REQUIRE_MOUNT=1; fi
# formatting and lints first: they fail in seconds, the tests take minutes
cargo fmt --all --check
cargo clippy --locked --workspace --all-targets -- -D warnings
# dependency direction: no module cycle, hmf uses only rulstm's annotation and sampler types
python3 scripts/module_graph.py "$root"
# A real single-node Slurm (munge, slurmctld, slurmd on localhost) for the sharded cache build's
# test: as root it is installed and started for sure, elsewhere when Slurm is already installed.
if [[ "$(id -u)" -eq 0 ]] || command -v slurmctld >/dev/null; then
  slurm_env="$(bash scripts/slurm/local_cluster.sh start)" # fails the script if Slurm does not start
  eval "$slurm_env"
  export UNIHAND_REQUIRE_SLURM=1
  trap 'bash scripts/slurm/local_cluster.sh stop' EXIT
else
  echo "test: no Slurm here (not root, not installed): its test says it was skipped" >&2
fi
echo "test: libtorch threads: ${OMP_NUM_THREADS:-all cores ($(nproc))}" >&2
cargo test --workspace --locked --no-fail-fast "$@"

fixtures="${UNIHAND_SHARED:-$root/tests/fixtures}"
variant="$(mktemp -d)"
trap 'rm -rf "$variant"; [[ -z "${UNIHAND_REQUIRE_SLURM:-}" ]] || bash scripts/slurm/local_cluster.sh stop' EXIT
python3 scripts/golden_variant.py "$fixtures" "$variant" >/dev/null
echo "test: parity tests against the variant golden set in $variant (other sizes, gap 50)" >&2
# --workspace keeps the feature set of the run above, so nothing is rebuilt
UNIHAND_SHARED="$variant" cargo test --locked --no-fail-fast --workspace --test golden_parity --test model_parity --test metrics_parity --test sampler_parity
