# One node (a workstation, kind or minikube): one replica, smaller requests, a
# ReadWriteOnce volume, and no PodDisruptionBudget, which would block draining the only node.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
patches:
  - target:
      kind: StatefulSet
      name: srdh
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/resources
        value:
          requests:
            cpu: "1"
            memory: 1Gi
          limits:
            memory: 4Gi
      - op: replace
        path: /spec/template/spec/containers/0/args/6
        value: --memory-budget-mib=3072
      - op: replace
        path: /spec/replicas
        value: 1
  # One node: a ReadWriteOnce volume is enough (every pod is on it), and smaller.
  - target:
      kind: PersistentVolumeClaim
      name: srdh-store
    patch: |-
      - op: replace
        path: /spec/accessModes
        value: ["ReadWriteOnce"]
      - op: replace
        path: /spec/resources/requests/storage
        value: 5Gi
  - target:
      kind: PodDisruptionBudget
      name: srdh
    patch: |-
      $patch: delete
      apiVersion: policy/v1
      kind: PodDisruptionBudget
      metadata:
        name: srdh
