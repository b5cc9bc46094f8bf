# htnlift controller: Deployment and Service. gRPC on 50054, Prometheus /metrics on 9104.
# Non-root (the image's uid 10001), read-only root filesystem; the shared state volume holds the
# learner's domain store and the caches (storage.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: controller
  labels: {app.kubernetes.io/name: controller, app.kubernetes.io/part-of: htnlift}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: controller}
  template:
    metadata:
      labels: {app.kubernetes.io/name: controller, app.kubernetes.io/part-of: htnlift}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9104", prometheus.io/path: /metrics}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: controller
          image: htnlift/controller:0.1.0
          args: ["htnlift", "serve", "controller"]
          env:
            - {name: HTNLIFT_CONTROLLER__HOST, value: "0.0.0.0"}
            - {name: HTNLIFT_BUS__CONNECT, value: "tcp/zenoh:7447"}
            - {name: HTNLIFT_LLM__ADDRESS, value: "dns:///llm:50051"}
            - {name: HTNLIFT_VISION__SHARDS, value: "vision-0.vision:50052,vision-1.vision:50052"}  # in shard order
            - {name: HTNLIFT_PLANNER__ADDRESS, value: "dns:///planner:50053"}
          ports:
            - {name: grpc, containerPort: 50054}
            - {name: metrics, containerPort: 9104}
          readinessProbe: {exec: {command: ["htnlift", "health", "controller"]}, periodSeconds: 5, timeoutSeconds: 5}
          livenessProbe: {exec: {command: ["htnlift", "health", "controller"]}, periodSeconds: 10, failureThreshold: 3, initialDelaySeconds: 30, timeoutSeconds: 5}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "500m", memory: 1Gi}
            limits: {cpu: "1", memory: 1Gi}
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
  name: controller
  labels: {app.kubernetes.io/name: controller, app.kubernetes.io/part-of: htnlift}
spec:
  selector: {app.kubernetes.io/name: controller}
  ports:
    - {name: grpc, port: 50054, targetPort: grpc}
    - {name: metrics, port: 9104, targetPort: metrics}
