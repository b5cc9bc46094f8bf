# htnlift learner: Deployment and Service. gRPC on 50055, Prometheus /metrics on 9105.
# Non-root (the image's uid 10001), read-only root filesystem; the shared state volume holds the
# learner's domain store and the caches (storage.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
  labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: htnlift}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: htnlift}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9105", prometheus.io/path: /metrics}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: learner
          image: htnlift/learner:0.1.0
          args: ["htnlift", "serve", "learner"]
          env:
            - {name: HTNLIFT_LEARNER__HOST, value: "0.0.0.0"}
            - {name: HTNLIFT_BUS__CONNECT, value: "tcp/zenoh:7447"}
            - {name: HTNLIFT_LLM__ADDRESS, value: "dns:///llm:50051"}
          ports:
            - {name: grpc, containerPort: 50055}
            - {name: metrics, containerPort: 9105}
          readinessProbe: {exec: {command: ["htnlift", "health", "learner"]}, periodSeconds: 5, timeoutSeconds: 5}
          livenessProbe: {exec: {command: ["htnlift", "health", "learner"]}, periodSeconds: 10, failureThreshold: 3, initialDelaySeconds: 30, timeoutSeconds: 5}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "2", memory: 8Gi}
            limits: {cpu: "2", memory: 8Gi}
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
  name: learner
  labels: {app.kubernetes.io/name: learner, app.kubernetes.io/part-of: htnlift}
spec:
  selector: {app.kubernetes.io/name: learner}
  ports:
    - {name: grpc, port: 50055, targetPort: grpc}
    - {name: metrics, port: 9105, targetPort: metrics}
