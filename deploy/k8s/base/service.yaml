# Headless: clients resolve every ready pod (dns:///srdh-headless:50051) and balance
# client-side with gRPC's round_robin policy.
apiVersion: v1
kind: Service
metadata:
  name: srdh-headless
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector: {}
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: http
      port: 9464
      targetPort: http
