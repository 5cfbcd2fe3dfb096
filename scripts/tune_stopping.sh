#!/usr/bin/env bash
# The early-stopping study behind the quick preset's rule (docs/runs.md, "When an arm stops"):
# arms that train all 40 epochs with per-fold selection accuracies recorded, on the main job's
# world and on the layout world whose hands carry nothing with the gated injection (where the
# old rule stopped the enhanced arm early), then every candidate rule replayed on them.
# Resumable: a rerun continues the runs' checkpoints.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${OUT:-$root/runs/tune-stopping}"
seeds="${SEEDS:-3}"
exp=("$root/scripts/experiments")
study=(run anticipation --branch rgb --seeds "$seeds" --patience 0 --selection-folds 2)
"${exp[@]}" "${study[@]}" --out "$out/layout-hs1-add"
"${exp[@]}" "${study[@]}" --hand-signal 0 --injection gated --out "$out/layout-hs0-gated"
"${exp[@]}" tune-stopping --runs "$out/layout-hs1-add,$out/layout-hs0-gated" --out "$out"
