#!/bin/bash
# One shard of a gecko sweep campaign per array task: task K runs `gecko sweep --shard K/N`,
# N being the array's size. Submit it with submit.sh beside it, which also queues the merge
# (docs/sweep.md); the array is 0-(N-1) and nothing else.
#SBATCH --job-name=gecko-sweep-shard
#SBATCH --array=0-9
#SBATCH --cpus-per-task=2
#SBATCH --mem=2G
#SBATCH --time=01:00:00
#SBATCH --output=gecko-sweep-shard-%A_%a.log
#
# The campaign, from the environment sbatch passes on (these are the defaults):
#   GECKO         the gecko binary, e.g. target/release/gecko of a checkout on the
#                 shared filesystem (all shards must run one build: the merge checks)
#   CONFIG        base config, relative to the directory sbatch was run from
#   RANGES        ranges file (empty: the built-in configs/sweep-ranges.toml)
#   SCENARIOS     the campaign's --n (all shards together)
#   SEED          the campaign's --seed
#   CAMPAIGN_DIR  shard K writes $CAMPAIGN_DIR/shard-K
set -u
GECKO=${GECKO:-gecko}
CONFIG=${CONFIG:-configs/paper.toml}
RANGES=${RANGES:-}
SCENARIOS=${SCENARIOS:-10000}
SEED=${SEED:-1}
CAMPAIGN_DIR=${CAMPAIGN_DIR:-out/campaign-seed-$SEED}

# --shard K/N needs the array to be exactly 0..N-1 (no step, no gaps).
min=${SLURM_ARRAY_TASK_MIN:-} max=${SLURM_ARRAY_TASK_MAX:-}
count=${SLURM_ARRAY_TASK_COUNT:-} task=${SLURM_ARRAY_TASK_ID:-}
if [ -z "$task" ] || [ -z "$count" ] || [ "$min" != 0 ] || [ "$max" != "$((count - 1))" ]; then
  echo "run as an array job with --array=0-(N-1): got task '$task', min '$min'," \
    "max '$max', count '$count'" >&2
  exit 2
fi

"$GECKO" sweep --config "$CONFIG" ${RANGES:+--ranges "$RANGES"} \
  --n "$SCENARIOS" --seed "$SEED" --no-plots \
  --threads "${SLURM_CPUS_PER_TASK:-1}" \
  --shard "$task/$count" \
  --out "$CAMPAIGN_DIR/shard-$task"
code=$?
# Exit 1 means a scenario broke a barrier: a result, which must not stop the merge
# (afterok); 2 is bad input.
[ "$code" -le 1 ] || exit "$code"
