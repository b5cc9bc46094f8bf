# The ALFRED data (read-only, filled by the operator; never in an image) and the shared state:
# the learner's domain store and every cache. ReadWriteMany, because the learner writes the
# versions that every planner replica loads when announced.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: alfred-data
  labels: {app.kubernetes.io/part-of: htnlift}
spec:
  accessModes: [ReadOnlyMany]
  resources: {requests: {storage: 20Gi}}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: htnlift-state
  labels: {app.kubernetes.io/part-of: htnlift}
spec:
  accessModes: [ReadWriteMany]
  resources: {requests: {storage: 10Gi}}
