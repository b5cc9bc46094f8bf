# The Zenoh router every service connects to (tcp/zenoh:7447): the project's own router image.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh
  labels: {app.kubernetes.io/name: zenoh, app.kubernetes.io/part-of: htnlift}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: zenoh}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zenoh, app.kubernetes.io/part-of: htnlift}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001, seccompProfile: {type: RuntimeDefault}}
      containers:
        - name: zenoh
          image: htnlift/router:0.1.0
          args: ["htnlift", "router"]
          env:
            - {name: HTNLIFT_ROUTER__LISTEN, value: "tcp/0.0.0.0:7447"}
          ports: [{name: zenoh, containerPort: 7447}]
          readinessProbe: {tcpSocket: {port: 7447}, periodSeconds: 5}
          livenessProbe: {tcpSocket: {port: 7447}, periodSeconds: 10}
          securityContext: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {cpu: 500m, memory: 256Mi}
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh
  labels: {app.kubernetes.io/name: zenoh, app.kubernetes.io/part-of: htnlift}
spec:
  selector: {app.kubernetes.io/name: zenoh}
  ports: [{name: zenoh, port: 7447, targetPort: zenoh}]
