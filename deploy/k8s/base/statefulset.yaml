# N replicas over one shared store: every pod mounts the same ReadWriteMany volume
# (pvc.yaml) at --data-dir and names itself in it by its pod name (--replica-name). A scene
# uploaded through one pod reaches the others within --poll-seconds; rebuilds take a lease
# in the store, so one pod builds a scene's tree and all serve it; a pod that dies while
# building leaves the rebuild to another. A StatefulSet keeps the pod names stable, so each
# pod finds its own part of the ray sets again after a restart.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: srdh
spec:
  serviceName: srdh-headless
  replicas: 3
  podManagementPolicy: Parallel
  selector:
    matchLabels: {}
  template:
    metadata:
      annotations:
        # Prometheus' kubernetes_sd scrape annotations (deploy/prometheus has the rules). The
        # endpoint is HTTPS with the server's certificate and needs a query-role token.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
        prometheus.io/scheme: https
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      terminationGracePeriodSeconds: 30
      containers:
        - name: srdh-server
          image: srdh-server:latest
          imagePullPolicy: IfNotPresent
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          args:
            - --listen=0.0.0.0:50051
            - --metrics-listen=0.0.0.0:9464
            - --data-dir=/var/lib/srdh
            - --tls-cert=/etc/srdh/tls/tls.crt
            - --tls-key=/etc/srdh/tls/tls.key
            - --auth-tokens=/etc/srdh/tokens/tokens
            - --memory-budget-mib=12288
            - --drain-seconds=20
            - --replica-name=$(POD_NAME)
            - --poll-seconds=2
          ports:
            - name: grpc
              containerPort: 50051
            - name: http
              containerPort: 9464
          # gRPC health (grpc.health.v1) over the server's TLS: Kubernetes' own grpc probe
          # speaks plaintext only, so the image's grpc-health-probe does it.
          readinessProbe:
            exec:
              command: ["grpc-health-probe", "-addr=127.0.0.1:50051", "-tls", "-tls-no-verify"]
            periodSeconds: 5
            timeoutSeconds: 3
          livenessProbe:
            exec:
              command: ["grpc-health-probe", "-addr=127.0.0.1:50051", "-tls", "-tls-no-verify"]
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 16Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/srdh
            - name: tls
              mountPath: /etc/srdh/tls
              readOnly: true
            - name: tokens
              mountPath: /etc/srdh/tokens
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: srdh-tls
            defaultMode: 0400
        - name: tokens
          secret:
            secretName: srdh-tokens
            defaultMode: 0400
        - name: data
          persistentVolumeClaim:
            claimName: srdh-store
