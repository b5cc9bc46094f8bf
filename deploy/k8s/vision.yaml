# htnlift vision: a StatefulSet of shards and their headless Service. gRPC on 50052, Prometheus
# /metrics on 9102. Vision is sharded by robot, not replicated: pod vision-<i> maps the robots
# whose name hashes to shard i of 2 (vision.shard "<i>/2", its pod index from the label Kubernetes
# 1.28+ sets), and each controller reaches its robot's shard by the pods' own DNS names
# (vision.shards in controller.yaml). Scaling means changing replicas, the "/2" below and
# vision.shards together.
# Non-root (the image's uid 10001), read-only root filesystem; the shared state volume holds the
# learner's domain store and the caches (storage.yaml).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: vision
  labels: {app.kubernetes.io/name: vision, app.kubernetes.io/part-of: htnlift}
spec:
  serviceName: vision
  replicas: 2
  podManagementPolicy: Parallel  # shards are independent: none waits for another to start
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
            - name: POD_INDEX
              valueFrom: {fieldRef: {fieldPath: "metadata.labels['apps.kubernetes.io/pod-index']"}}
            - {name: HTNLIFT_VISION__SHARD, value: "$(POD_INDEX)/2"}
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
  clusterIP: None  # headless: vision-<i>.vision names each shard's pod
  selector: {app.kubernetes.io/name: vision}
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
    - {name: metrics, port: 9102, targetPort: metrics}
