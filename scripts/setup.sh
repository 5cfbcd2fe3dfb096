#!/usr/bin/env bash
# One-time set-up on a fresh Debian 12 machine with Rust, Python/pip and root: system packages
# for the -sys crates and a CPU-only libtorch (scripts/libtorch.sh). Idempotent and quiet when
# everything is already there.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

need=()
for pkg in libhdf5-dev pkg-config; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if ((${#need[@]})); then
  sudo=""
  [[ "$(id -u)" -ne 0 ]] && sudo="sudo"
  echo "setup: installing ${need[*]} with apt-get" >&2
  $sudo apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${need[@]}" >&2
fi
command -v cargo >/dev/null || { echo "setup: cargo not found; install Rust (rustup) first" >&2; exit 1; }
command -v python3 >/dev/null || { echo "setup: python3 not found; it is needed to fetch libtorch with pip" >&2; exit 1; }
bash "$root/scripts/libtorch.sh" >/dev/null
# h5py, for the test that reads the HM cache from Python (optional for everything else)
if ! python3 -c "import h5py" >/dev/null 2>&1; then
  python3 -m pip install -q h5py >&2 2>/dev/null || echo "setup: could not install h5py; the h5py check will be skipped" >&2
fi
