#!/usr/bin/env bash
# Submits a sharded HM cache build: a job array of $SHARDS tasks (cache_array.sbatch) and a merge
# job that starts when all of them succeeded (cache_merge.sbatch). Prints both job ids.
#   DATA=... CHECKPOINT=... CACHE=/shared/hm SHARDS=16 scripts/slurm/submit_cache.sh [sbatch flags]
# Extra arguments go to both sbatch calls (e.g. --partition, --account, --time). CPUS and MEM
# override the tasks' --cpus-per-task and --mem; LOGS is the folder of the jobs' output
# (default $CACHE/logs); WAIT=1 waits for the merge job and exits with its status.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
: "${DATA:?set DATA}" "${CHECKPOINT:?set CHECKPOINT}" "${CACHE:?set CACHE}" "${SHARDS:?set SHARDS}"
export DATA CHECKPOINT CACHE SHARDS
logs="${LOGS:-$CACHE/logs}"
mkdir -p "$CACHE" "$logs"
task_flags=()
[[ -n "${CPUS:-}" ]] && task_flags+=(--cpus-per-task "$CPUS")
[[ -n "${MEM:-}" ]] && task_flags+=(--mem "$MEM")
array=$(sbatch --parsable --export=ALL --array="0-$((SHARDS - 1))" "${task_flags[@]}" \
  --output="$logs/%x-%A_%a.out" "$@" "$here/cache_array.sbatch")
array="${array%%;*}"
wait_flag=()
[[ "${WAIT:-0}" == 1 ]] && wait_flag=(--wait)
echo "array job $array: $SHARDS tasks building $CACHE/part-K-of-$SHARDS/"
echo "merge job after it (afterok:$array); logs in $logs"
sbatch --parsable --export=ALL --dependency="afterok:$array" --kill-on-invalid-dep=yes \
  --output="$logs/%x-%j.out" "${wait_flag[@]}" "$@" "$here/cache_merge.sbatch"
