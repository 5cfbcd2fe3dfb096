#!/usr/bin/env bash
# Merges the parts of a sharded HM cache build into $CACHE (after every array task succeeded:
# submit_cache.sh makes it depend on the array with afterok). It refuses a missing or unfinished
# part, naming the task to resubmit; rerun it after that task succeeded.
# Environment: CACHE; optional EXPERIMENTS, CLIPS_PER_SHARD (as the build's, default 256).
#SBATCH --job-name=hm-cache-merge
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
set -euo pipefail
: "${CACHE:?set CACHE}"
"${EXPERIMENTS:-experiments}" cache merge --cache "$CACHE" --clips-per-shard "${CLIPS_PER_SHARD:-256}"
exec "${EXPERIMENTS:-experiments}" cache inspect --cache "$CACHE" --verify
