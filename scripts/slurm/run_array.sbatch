#!/usr/bin/env bash
# One job of a run whose RU-LSTM arms are a job array (submitted by submit_run.sh):
#   MODE=prepare  `experiments run $RUN_ARGS --prepare-only`: Uni-Hand trained, caches built
#   MODE=task     array task K: `run $RUN_ARGS --arm-task K/$TASKS`, its share of the (seed, arm)
#                 trainings (k mod TASKS = K) into $OUT/checkpoints/
#   MODE=report   `run $RUN_ARGS`: every arm evaluated from its checkpoint, the report written
# Resubmit a failed task alone with `sbatch --array=K --export=ALL,MODE=task run_array.sbatch`: it
# resumes its arms from their last epoch; then resubmit the report job.
#
# Environment: RUN_ARGS (the `run` arguments, e.g. "anticipation --branch rgb --seeds 5"), OUT
# (the run folder), TASKS (array size), all on a filesystem every node sees; jobs run in the
# submit directory, whose .cache/ holds Uni-Hand and the caches the tasks share. Optional
# EXPERIMENTS (the binary, default `experiments` on PATH).
#SBATCH --job-name=run-arms
#SBATCH --cpus-per-task=1
#SBATCH --mem=4G
set -euo pipefail
: "${RUN_ARGS:?set RUN_ARGS}" "${OUT:?set OUT}" "${MODE:?set MODE}"
# libtorch (OpenMP and MKL) uses exactly the CPUs Slurm gave the job
export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}" MKL_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"
exe="${EXPERIMENTS:-experiments}"
# shellcheck disable=SC2086 # RUN_ARGS is a list of arguments
case "$MODE" in
  prepare) exec "$exe" run $RUN_ARGS --out "$OUT" --prepare-only ;;
  task)
    : "${TASKS:?set TASKS}" "${SLURM_ARRAY_TASK_ID:?run as an array task}"
    exec "$exe" run $RUN_ARGS --out "$OUT" --arm-task "$SLURM_ARRAY_TASK_ID/$TASKS" ;;
  report) exec "$exe" run $RUN_ARGS --out "$OUT" ;;
  *) echo "run_array.sbatch: MODE must be prepare, task or report (got $MODE)" >&2; exit 2 ;;
esac
