# htnlift planner: Deployment and Service. gRPC on 50053, Prometheus /metrics on 9103.
# Non-root (the image's uid 10001), read-only root filesystem; the shared state volume holds the
# learner's domain store and the caches (storage.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: planner
  labels: {app.kubernetes.io/name: planner, app.kubernetes.io/part-of: htnlift}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: planner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: planner, app.kubernetes.io/part-of: htnlift}
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9103", prometheus.io/path: /metrics}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: planner
          image: htnlift/planner:0.1.0
          args: ["htnlift", "serve", "planner"]
          env:
            - {name: HTNLIFT_PLANNER__HOST, value: "0.0.0.0"}
            - {name: HTNLIFT_BUS__CONNECT, value: "tcp/zenoh:7447"}
            # the search: inprocess, aries, panda (built into the image, /opt/panda) or portfolio
            - {name: HTNLIFT_PLANNER__BACKEND, value: "inprocess"}
          ports:
            - {name: grpc, containerPort: 50053}
            - {name: metrics, containerPort: 9103}
          readinessProbe: {exec: {command: ["htnlift", "health", "planner"]}, periodSeconds: 5, timeoutSeconds: 5}
          livenessProbe: {exec: {command: ["htnlift", "health", "planner"]}, periodSeconds: 10, failureThreshold: 3, initialDelaySeconds: 30, timeoutSeconds: 5}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 5Gi}  # PANDA (planner.backend panda): 2 steps of child_memory_mib
          volumeMounts:
            - {name: alfred, mountPath: /data/alfred, readOnly: true}
            - {name: state, mountPath: /var/lib/htnlift}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - {name: alfred, persistentVolumeClaim: {claimName: alfred-data, readOnly: true}}
        - {name: state, persistentVolumeClaim: {claimName: htnlift-state}}
        - {name: tmp, emptyDir: {sizeLimit: 2Gi}}  # PANDA: 2 searches of 5 files of child_file_mib
---
apiVersion: v1
kind: Service
metadata:
  name: planner
  labels: {app.kubernetes.io/name: planner, app.kubernetes.io/part-of: htnlift}
spec:
  # headless: the name resolves to every ready pod, and clients (dns:///planner:50053) balance
  # round-robin over them; a ClusterIP pinned each client's one HTTP/2 connection to one pod
  clusterIP: None
  selector: {app.kubernetes.io/name: planner}
  ports:
    - {name: grpc, port: 50053, targetPort: grpc}
    - {name: metrics, port: 9103, targetPort: metrics}
