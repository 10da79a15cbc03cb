# A gecko sweep campaign on Kubernetes: 10,000 scenarios (seed 1) in 10 shards, one pod
# each (an Indexed Job: pod K runs `gecko sweep --shard K/10`), then a Job that merges the
# 10 shard directories into the outputs of the unsharded run (docs/sweep.md).
#
#   kubectl apply -f configs/cluster/sweep-job.yaml
#   kubectl wait --for=condition=complete job/gecko-sweep-merge --timeout=6h
#
# The image is configs/cluster/Containerfile pushed to a registry the cluster pulls from:
# set `image` in both Jobs to it. The volume must be mountable by every pod at once
# (ReadWriteMany: NFS, CephFS, a cloud file store). To change the campaign, change
# SCENARIOS / SEED / CONFIG in both Jobs, and N in four places: `completions`, the `/10` of
# --shard, the shard count the merge waits for, and the shard directories it lists
# (tests/cluster.rs checks that they agree).
#
# Exit codes: gecko sweep exits 1 when a scenario broke a barrier, a result and not a
# failure, so the pods map it to 0; 2 (bad input) fails the whole Job at once.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gecko-sweep-data
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 10Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: gecko-sweep-shards
spec:
  completionMode: Indexed
  completions: 10
  parallelism: 10
  backoffLimit: 3
  podFailurePolicy:
    rules:
      - action: FailJob
        onExitCodes:
          containerName: shard
          operator: In
          values: [2]
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: gecko-sweep:latest
          workingDir: /opt/gecko
          env:
            - name: CAMPAIGN_DIR
              value: /data/campaign-seed-1
            - name: CONFIG
              value: configs/paper.toml
            - name: RANGES
              value: ""   # empty: the built-in ranges (configs/sweep-ranges.toml)
            - name: SCENARIOS
              value: "10000"
            - name: SEED
              value: "1"
          # 1000 scenarios per shard: about 12 min on 2 cores (docs/results.md). gecko uses
          # as many threads as the pod's CPU limit allows.
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          command:
            - sh
            - -c
            - |
              gecko sweep --config "$CONFIG" ${RANGES:+--ranges "$RANGES"} \
                --n "$SCENARIOS" --seed "$SEED" --no-plots \
                --shard "$JOB_COMPLETION_INDEX/10" \
                --out "$CAMPAIGN_DIR/shard-$JOB_COMPLETION_INDEX"
              code=$?
              [ "$code" -le 1 ] || exit "$code"
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: gecko-sweep-data
---
# The merge: its init container waits until every shard has written shard.json (a shard
# writes it last, by rename), then `gecko sweep merge` checks that the 10 shards belong to
# one campaign and writes sweep.json, scenarios.csv, failures.png and timing.json to
# $CAMPAIGN_DIR/merged. If a shard fails for good, the deadline ends the wait.
apiVersion: batch/v1
kind: Job
metadata:
  name: gecko-sweep-merge
spec:
  backoffLimit: 1
  activeDeadlineSeconds: 21600
  template:
    spec:
      restartPolicy: Never
      initContainers:
        - name: wait-for-shards
          image: gecko-sweep:latest
          env:
            - name: CAMPAIGN_DIR
              value: /data/campaign-seed-1
          command:
            - sh
            - -c
            - |
              k=0
              while [ "$k" -lt 10 ]; do
                until [ -f "$CAMPAIGN_DIR/shard-$k/shard.json" ]; do sleep 30; done
                k=$((k + 1))
              done
          volumeMounts:
            - name: data
              mountPath: /data
      containers:
        - name: merge
          image: gecko-sweep:latest
          workingDir: /opt/gecko
          env:
            - name: CAMPAIGN_DIR
              value: /data/campaign-seed-1
          command:
            - sh
            - -c
            - |
              gecko sweep merge --out "$CAMPAIGN_DIR/merged" \
                "$CAMPAIGN_DIR/shard-0" "$CAMPAIGN_DIR/shard-1" "$CAMPAIGN_DIR/shard-2" \
                "$CAMPAIGN_DIR/shard-3" "$CAMPAIGN_DIR/shard-4" "$CAMPAIGN_DIR/shard-5" \
                "$CAMPAIGN_DIR/shard-6" "$CAMPAIGN_DIR/shard-7" "$CAMPAIGN_DIR/shard-8" \
                "$CAMPAIGN_DIR/shard-9"
              code=$?
              [ "$code" -le 1 ] || exit "$code"
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: gecko-sweep-data
