# In: gRPC from pods labelled srdh-client=true, the HTTP side from the monitoring namespace.
# Out: nothing; the server calls no one.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: srdh
spec:
  podSelector:
    matchLabels: {}
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              srdh-client: "true"
      ports:
        - port: 50051
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9464
          protocol: TCP
  egress: []
