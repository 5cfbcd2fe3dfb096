#!/usr/bin/env bash
# Submits `experiments run` with its RU-LSTM arms as a job array: a prepare job (Uni-Hand and the
# caches), an array of $TASKS tasks that depends on it (each trains its share of the seeds x
# arms), and a report job after all of them (every arm evaluated, the report written). Prints
# the three job ids.
#   RUN_ARGS="anticipation --branch rgb --seeds 5" OUT=/shared/runs/main TASKS=10 \
#     scripts/slurm/submit_run.sh [sbatch flags]
# Extra arguments go to every sbatch call (e.g. --partition, --account, --time). CPUS and MEM
# override the jobs' --cpus-per-task and --mem (the prepare job gets PREP_CPUS, default 2);
# LOGS is the folder of the jobs' output (default $OUT/logs); WAIT=1 waits for the report job and
# exits with its status. Run it from the folder whose .cache/ the jobs share.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
: "${RUN_ARGS:?set RUN_ARGS}" "${OUT:?set OUT}" "${TASKS:?set TASKS}"
export RUN_ARGS OUT TASKS
logs="${LOGS:-$OUT/logs}"
mkdir -p "$OUT" "$logs"
flags=()
[[ -n "${CPUS:-}" ]] && flags+=(--cpus-per-task "$CPUS")
[[ -n "${MEM:-}" ]] && flags+=(--mem "$MEM")
prep=$(sbatch --parsable --export=ALL,MODE=prepare --cpus-per-task "${PREP_CPUS:-2}" \
  ${MEM:+--mem "$MEM"} --output="$logs/%x-prepare-%j.out" "$@" "$here/run_array.sbatch")
prep="${prep%%;*}"
array=$(sbatch --parsable --export=ALL,MODE=task --array="0-$((TASKS - 1))" "${flags[@]}" \
  --dependency="afterok:$prep" --kill-on-invalid-dep=yes --output="$logs/%x-%A_%a.out" "$@" \
  "$here/run_array.sbatch")
array="${array%%;*}"
wait_flag=()
[[ "${WAIT:-0}" == 1 ]] && wait_flag=(--wait)
echo "prepare job $prep; array job $array: $TASKS tasks after it; report job after the array"
echo "logs in $logs"
sbatch --parsable --export=ALL,MODE=report "${flags[@]}" --dependency="afterok:$array" \
  --kill-on-invalid-dep=yes --output="$logs/%x-report-%j.out" "${wait_flag[@]}" "$@" \
  "$here/run_array.sbatch"
