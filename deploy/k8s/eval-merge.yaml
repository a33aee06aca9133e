# The merge of deploy/k8s/eval-shards.yaml's shards into the report one unsharded run gives
# (deploy/k8s/README.md). It waits until all SHARDS shard.json files of RUN exist (a shard writes
# its shard.json last, whole), then runs `farsight report merge` into $RESULTS/$RUN/merged. It can
# be applied together with the shards; activeDeadlineSeconds bounds the wait.
# SHARDS and RUN must be those of eval-shards.yaml (tests/fleet.rs checks that).
apiVersion: batch/v1
kind: Job
metadata:
  name: farsight-eval-merge
  labels:
    app.kubernetes.io/name: farsight
    app.kubernetes.io/component: eval-merge
spec:
  backoffLimit: 2
  activeDeadlineSeconds: 86400
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: farsight
        app.kubernetes.io/component: eval-merge
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: merge
          image: farsight:latest
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          args:
            - >-
              dir="$RESULTS/$RUN";
              until [ "$(ls "$dir"/shard-*/shard.json 2>/dev/null | wc -l)" -ge "$SHARDS" ]; do
              echo "waiting for $SHARDS shards in $dir"; sleep 15; done;
              exec farsight report merge "$dir"/shard-* --out "$dir/merged"
          env:
            - name: SHARDS
              value: "4"
            - name: RUN
              value: run-1
            - name: RESULTS
              value: /results
            - name: FARSIGHT__LOG__FORMAT
              value: json
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            # The dataset only for the overlays (frames drawn with their boxes); without it the
            # merged report has every figure and chart but no overlays.
            - name: data
              mountPath: /data
              readOnly: true
            - name: results
              mountPath: /results
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: farsight-kitti
            readOnly: true
        - name: results
          persistentVolumeClaim:
            claimName: farsight-results
        - name: tmp
          emptyDir: {}
