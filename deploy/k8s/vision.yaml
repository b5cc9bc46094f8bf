# htnlift vision: Deployment and Service. gRPC on 50052, Prometheus /metrics on 9102.
# Non-root (the image's uid 10001), read-only root filesystem; the shared state volume holds the
# learner's domain store and the caches (storage.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vision
  labels: {app.kubernetes.io/name: vision, app.kubernetes.io/part-of: htnlift}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: vision}
  template:
    metadata:
      labels: {app.kubernetes.io/name: vision, app.kubernetes.io/part-of: htnlift}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9102", prometheus.io/path: /metrics}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: vision
          image: htnlift/vision:0.1.0
          args: ["htnlift", "serve", "vision"]
          env:
            - {name: HTNLIFT_VISION__HOST, value: "0.0.0.0"}
            - {name: HTNLIFT_BUS__CONNECT, value: "tcp/zenoh:7447"}
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9102}
          readinessProbe: {exec: {command: ["htnlift", "health", "vision"]}, periodSeconds: 5, timeoutSeconds: 5}
          livenessProbe: {exec: {command: ["htnlift", "health", "vision"]}, periodSeconds: 10, failureThreshold: 3, initialDelaySeconds: 30, timeoutSeconds: 5}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 2Gi}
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
  name: vision
  labels: {app.kubernetes.io/name: vision, app.kubernetes.io/part-of: htnlift}
spec:
  selector: {app.kubernetes.io/name: vision}
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
    - {name: metrics, port: 9102, targetPort: metrics}
