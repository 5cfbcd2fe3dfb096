#!/usr/bin/env bash
# The reference RU-LSTM and ours at the reference configuration, one after the other, twice
# (reference, ours, reference, ours), each pass's files under OUT/pass<k>/.
# Usage: scripts/peers/rulstm_side_by_side.sh PYTHON RULSTM_DIR [OUT] [PRECISIONS]
#   PYTHON: a python3 with torch (e.g. a venv's bin/python); RULSTM_DIR: the reference's RULSTM
#   folder; OUT default runs/bench-peers/rulstm; PRECISIONS default f32,bf16.
set -euo pipefail
py="$1"; ref="$2"; out="${3:-runs/bench-peers/rulstm}"; prec="${4:-f32,bf16}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
exe="$root/target/release/experiments"
[[ -x "$exe" ]] || { echo "build first: cargo build --release -p experiments" >&2; exit 1; }
for k in 1 2; do
  mkdir -p "$out/pass$k"
  "$py" "$root/scripts/peers/rulstm_reference.py" --rulstm "$ref" --reps 3 --threads 2 \
    --json "$out/pass$k/reference.json"
  "$exe" bench rulstm --reps 3 --precision "$prec" --rulstm-peer "$out/pass$k/reference.json" \
    --out "$out/pass$k"
done
grep -h "reference\|evaluation batch\|training step" "$out"/pass*/bench-rulstm.txt
