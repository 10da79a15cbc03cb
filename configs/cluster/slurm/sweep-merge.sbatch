#!/bin/bash
# Merges the N shards of a gecko sweep campaign (sweep-shards.sbatch) into the outputs of
# the unsharded run, in $CAMPAIGN_DIR/merged. submit.sh queues it with
# --dependency=afterok on the shards' array and SHARDS=N.
#SBATCH --job-name=gecko-sweep-merge
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --time=00:30:00
#SBATCH --output=gecko-sweep-merge-%j.log
set -u
GECKO=${GECKO:-gecko}
SEED=${SEED:-1}
CAMPAIGN_DIR=${CAMPAIGN_DIR:-out/campaign-seed-$SEED}
: "${SHARDS:?SHARDS (the number of shards, N) is not set: submit with submit.sh}"

# Every shard directory, 0 to N-1: the merge names any that is missing or of another
# campaign.
dirs=()
for ((k = 0; k < SHARDS; k++)); do
  dirs+=("$CAMPAIGN_DIR/shard-$k")
done
"$GECKO" sweep merge --out "$CAMPAIGN_DIR/merged" "${dirs[@]}"
code=$?
[ "$code" -le 1 ] || exit "$code"
