# N shards of one evaluation, as a Kubernetes Indexed Job (deploy/k8s/README.md). Pod k gets
# JOB_COMPLETION_INDEX = k (0-based) and runs `farsight eval --shard k+1/N`: every N-th frame of the
# folder, starting at frame k+1, so the N pods together process every frame exactly once
# (tests/fleet.rs runs this command for every index and checks it). Each writes its report and
# shard.json into $RESULTS/$RUN/shard-<k+1>; deploy/k8s/eval-merge.yaml merges them.
#
# SHARDS must equal spec.completions (tests/fleet.rs checks that too). Change RUN for every new
# evaluation, so a merge never mixes the shards of two runs.
apiVersion: batch/v1
kind: Job
metadata:
  name: farsight-eval-shards
  labels:
    app.kubernetes.io/name: farsight
    app.kubernetes.io/component: eval-shard
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  # A failed shard is retried on its own (Kubernetes >= 1.29), up to twice.
  backoffLimitPerIndex: 2
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: farsight
        app.kubernetes.io/component: eval-shard
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001   # the image's farsight user (deploy/Dockerfile)
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: eval
          image: farsight:latest   # deploy/Dockerfile, pushed to your registry
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec farsight eval --kitti "$KITTI" --modes "$MODES"
              --shard "$((JOB_COMPLETION_INDEX + 1))/$SHARDS"
              --out "$RESULTS/$RUN/shard-$((JOB_COMPLETION_INDEX + 1))"
          env:
            - name: SHARDS
              value: "4"   # = spec.completions
            - name: RUN
              value: run-1
            - name: KITTI
              value: /data/kitti/object
            - name: MODES
              value: baseline,sahi,dynamic
            - name: RESULTS
              value: /results
            - name: FARSIGHT__LOG__FORMAT
              value: json
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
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
