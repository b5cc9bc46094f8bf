# htnlift llm: Deployment and Service. gRPC on 50051, Prometheus /metrics on 9101.
# Non-root (the image's uid 10001), read-only root filesystem; the shared state volume holds the
# learner's domain store and the caches (storage.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: llm
  labels: {app.kubernetes.io/name: llm, app.kubernetes.io/part-of: htnlift}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: llm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: llm, app.kubernetes.io/part-of: htnlift}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9101", prometheus.io/path: /metrics}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: llm
          image: htnlift/llm:0.1.0
          args: ["htnlift", "serve", "llm"]
          env:
            - {name: HTNLIFT_LLM__HOST, value: "0.0.0.0"}
            - {name: HTNLIFT_BUS__CONNECT, value: "tcp/zenoh:7447"}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9101}
          readinessProbe: {exec: {command: ["htnlift", "health", "llm"]}, periodSeconds: 5, timeoutSeconds: 5}
          livenessProbe: {exec: {command: ["htnlift", "health", "llm"]}, periodSeconds: 10, failureThreshold: 3, initialDelaySeconds: 60, timeoutSeconds: 5}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 3Gi}
            limits: {cpu: "2", memory: 3Gi}
          volumeMounts:
            - {name: alfred, mountPath: /data/alfred, readOnly: true}
            - {name: state, mountPath: /var/lib/htnlift}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - {name: alfred, persistentVolumeClaim: {claimName: alfred-data, readOnly: true}}
        - {name: state, persistentVolumeClaim: {claimName: htnlift-state}}
        - {name: tmp, emptyDir: {sizeLimit: 1Gi}}
---
apiVersion: v1
kind: Service
metadata:
  name: llm
  labels: {app.kubernetes.io/name: llm, app.kubernetes.io/part-of: htnlift}
spec:
  # headless: the name resolves to every ready pod, and clients (dns:///llm:50051) balance
  # round-robin over them; a ClusterIP pinned each client's one HTTP/2 connection to one pod
  clusterIP: None
  selector: {app.kubernetes.io/name: llm}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9101, targetPort: metrics}
