apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: chorus-models
spec:
  # Needs a storage class that offers ReadOnlyMany (NFS, CephFS, a cloud file store).
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 1Gi
