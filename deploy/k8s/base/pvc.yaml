# The checkpoint, /models/best_ckpt, mounted read-only by every replica: a volume that several
# nodes can mount at once (ReadOnlyMany; e.g. NFS, a CSI driver's snapshot clone), filled before
# the first rollout. The image never contains the weights.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sm4depth-models
  labels:
    app.kubernetes.io/name: sm4depth
    app.kubernetes.io/component: models
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 2Gi
