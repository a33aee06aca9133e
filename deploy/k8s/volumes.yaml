# The two volumes the evaluation Jobs mount (deploy/k8s/README.md):
#   farsight-kitti    the recorded drives, read-only by every shard (a KITTI object folder at
#                     kitti/object, or any folder `farsight eval --kitti` reads);
#   farsight-results  where each shard writes its report and the merge Job the merged one:
#                     ReadWriteMany, since the shards run on several nodes at once.
# Both need a storage class that offers ReadWriteMany / ReadOnlyMany (NFS, CephFS, EFS, Filestore,
# Azure Files, …): set storageClassName to yours, or bind them to existing PersistentVolumes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: farsight-kitti
  labels:
    app.kubernetes.io/name: farsight
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 20Gi
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: farsight-results
  labels:
    app.kubernetes.io/name: farsight
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 10Gi
