#!/usr/bin/env bash
# MMTwin and our Uni-Hand at the `paper` sizes (batch 64, 10 observed + 4 future frames), one
# after the other, PASSES times (MMTwin, ours, MMTwin, ours, ...), each pass's files under
# OUT/pass<k>/. Both sample with the same HMF gap (27: 38 visits; 9 is the paper's 112).
# Usage: scripts/peers/unihand_side_by_side.sh PYTHON MMTWIN_DIR [OUT] [GAP] [PRECISIONS] [PASSES]
#   PYTHON: a python3 with torch and einops; MMTWIN_DIR: an MMTwin checkout; OUT default
#   runs/bench-peers/unihand; GAP default 27; PRECISIONS default f32,bf16; PASSES default 2.
set -euo pipefail
py="$1"; mmtwin="$2"; out="${3:-runs/bench-peers/unihand}"; gap="${4:-27}"; prec="${5:-f32,bf16}"
passes="${6:-2}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
exe="$root/target/release/experiments"
[[ -x "$exe" ]] || { echo "build first: cargo build --release -p experiments" >&2; exit 1; }
for k in $(seq 1 "$passes"); do
  mkdir -p "$out/pass$k"
  "$py" "$root/scripts/peers/mmtwin_step.py" --mmtwin "$mmtwin" --batch 64 --past 10 --future 4 \
    --gap "$gap" --reps 2 --threads 2 --json "$out/pass$k/mmtwin.json" > "$out/pass$k/mmtwin.log"
  "$exe" bench unihand --preset paper --reps 2 --hmf-gap "$gap" --precision "$prec" \
    --unihand-peer "$out/pass$k/mmtwin.json" --out "$out/pass$k"
done
grep -h "^## \|training step\|full sampling run\|MMTwin" "$out"/pass*/bench-unihand.txt
