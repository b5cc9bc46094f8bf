# The Zenoh router every service connects to (tcp/zenoh:7447).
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
      containers:
        - name: zenoh
          image: eclipse/zenoh:1.10.2
          args: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
          ports: [{name: zenoh, containerPort: 7447}]
          livenessProbe: {tcpSocket: {port: 7447}, periodSeconds: 10}
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh
spec:
  selector: {app.kubernetes.io/name: zenoh}
  ports: [{name: zenoh, port: 7447, targetPort: zenoh}]
