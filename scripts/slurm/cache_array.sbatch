#!/usr/bin/env bash
# One task of a sharded HM cache build: task K builds part K of $SHARDS into $CACHE/part-K-of-N/.
# Submitted by submit_cache.sh (or by hand: sbatch --array=0-$((SHARDS-1)) --export=ALL ...).
# Resubmit a failed task alone with `sbatch --array=K --export=ALL cache_array.sbatch`: it resumes
# from the part's finished shards, and SHARDS (not the array's size) says how many parts there are.
#
# Environment: DATA (data root), CHECKPOINT (Uni-Hand checkpoint folder), CACHE (cache folder, on a
# filesystem every node sees), SHARDS (number of parts); optional EXPERIMENTS (the binary, default
# `experiments` on PATH), CLIPS_PER_SHARD (default 256), CACHE_ARGS (more `cache build` flags, the
# same for every task: pooling, seed, steps, split; on GPU nodes `--device cuda` with
# `sbatch --gres=gpu:1`, and then every task of the cache on a GPU: kernels round differently).
#SBATCH --job-name=hm-cache
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
set -euo pipefail
: "${DATA:?set DATA}" "${CHECKPOINT:?set CHECKPOINT}" "${CACHE:?set CACHE}" "${SHARDS:?set SHARDS}"
: "${SLURM_ARRAY_TASK_ID:?run as an array task}"
# libtorch (OpenMP and MKL) uses exactly the CPUs Slurm gave the task
export OMP_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}" MKL_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"
# shellcheck disable=SC2086 # CACHE_ARGS is a list of flags
exec "${EXPERIMENTS:-experiments}" cache build --data "$DATA" --checkpoint "$CHECKPOINT" \
  --out "$CACHE" --shard "$SLURM_ARRAY_TASK_ID/$SHARDS" \
  --clips-per-shard "${CLIPS_PER_SHARD:-256}" ${CACHE_ARGS:-}
