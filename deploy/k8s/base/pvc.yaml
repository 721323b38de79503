# The shared store: one volume every replica mounts read-write at --data-dir. It needs a
# storage class whose volumes are ReadWriteMany and honour POSIX advisory locks, which the
# rebuild lease is (NFSv4, CephFS, Azure Files NFS, EFS): set storageClassName to yours.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: srdh-store
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
