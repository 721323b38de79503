# srdh-server on Kubernetes: `kubectl apply -k deploy/k8s/base` (or an overlay).
# Before applying, create the two Secrets the pods mount (names below):
#   kubectl create secret tls srdh-tls --cert=server.pem --key=server.key
#   kubectl create secret generic srdh-tokens --from-file=tokens=tokens.txt   # "TOKEN ROLE" lines
# Replicas: 3, over one ReadWriteMany volume (pvc.yaml: set its storageClassName to one
# that offers ReadWriteMany with POSIX locks, such as NFSv4 or CephFS).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: srdh
      app.kubernetes.io/component: server
    includeSelectors: true
resources:
  - statefulset.yaml
  - pvc.yaml
  - service.yaml
  - poddisruptionbudget.yaml
  - networkpolicy.yaml
