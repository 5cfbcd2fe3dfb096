#!/usr/bin/env bash
# One-time set-up on a fresh Debian 12 machine with Rust, Python/pip and root: system packages
# for the -sys crates (HDF5; OpenCV's core, imgproc, imgcodecs, features2d, calib3d and flann, and
# clang for the opencv crate's bindings) and a CPU-only libtorch (scripts/libtorch.sh). Idempotent
# and quiet when everything is already there.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

need=()
for pkg in libhdf5-dev pkg-config libopencv-core-dev libopencv-imgproc-dev libopencv-imgcodecs-dev \
  libopencv-features2d-dev libopencv-calib3d-dev libopencv-flann-dev clang libclang-dev; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if ((${#need[@]})); then
  sudo=""
  [[ "$(id -u)" -ne 0 ]] && sudo="sudo"
  echo "setup: installing ${need[*]} with apt-get" >&2
  $sudo apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${need[@]}" >&2
fi
command -v cargo >/dev/null || { echo "setup: cargo not found; install Rust (rustup) first" >&2; exit 1; }
for comp in rustfmt clippy; do
  cargo "${comp/rustfmt/fmt}" --version >/dev/null 2>&1 || rustup component add "$comp" >&2 || { echo "setup: cargo $comp missing; install it with rustup component add $comp" >&2; exit 1; }
done
command -v python3 >/dev/null || { echo "setup: python3 not found; it is needed to fetch libtorch with pip" >&2; exit 1; }
bash "$root/scripts/libtorch.sh" >/dev/null
# Python readers the tests use for sure: NumPy (scripts/golden_variant.py), h5py (reading the HM
# cache) and lmdb 1.4.1 (reading the LMDB export as the reference RU-LSTM does)
for spec in numpy:numpy h5py:h5py lmdb:lmdb==1.4.1; do
  mod="${spec%%:*}"; req="${spec#*:}"
  if ! python3 -c "import $mod" >/dev/null 2>&1; then
    python3 -m pip install -q "$req" >&2 || { echo "setup: could not install $req with pip" >&2; exit 1; }
  fi
done
