apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: srdh
spec:
  minAvailable: 1
  selector:
    matchLabels: {}
