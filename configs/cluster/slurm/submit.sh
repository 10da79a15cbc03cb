#!/bin/bash
# Queues a gecko sweep campaign on Slurm: the shards as one array job
# (sweep-shards.sbatch, N = its --array size), then the merge, which starts once every
# shard has ended well (--dependency=afterok). Run it from the directory the campaign's
# paths are relative to (a checkout's root), with the campaign in the environment:
#   GECKO=$PWD/target/release/gecko SCENARIOS=100000 SEED=1 bash configs/cluster/slurm/submit.sh
set -euo pipefail
here=$(dirname "$0")
# N from the array line, so that it is written once.
range=$(sed -n 's/^#SBATCH --array=\([0-9-]*\).*/\1/p' "$here/sweep-shards.sbatch")
case "$range" in
  0-[0-9]*) shards=$((${range#0-} + 1)) ;;
  *) echo "sweep-shards.sbatch: --array must be 0-(N-1), found '$range'" >&2; exit 2 ;;
esac
jobid=$(sbatch --parsable "$here/sweep-shards.sbatch")
jobid=${jobid%%;*}   # --parsable prints "id" or "id;cluster"
merge=$(sbatch --parsable --dependency="afterok:$jobid" --export="ALL,SHARDS=$shards" \
  "$here/sweep-merge.sbatch")
echo "shards: job $jobid (array 0-$((shards - 1))), merge: job ${merge%%;*}"
