# Only htnlift's own pods (the router, the five services; the robot-side controller among them)
# reach each other; Prometheus (a pod labelled app.kubernetes.io/name: prometheus) reaches only
# the metrics ports. Everything else is denied, both ways, except DNS.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: htnlift
  labels: {app.kubernetes.io/part-of: htnlift}
spec:
  podSelector: {matchLabels: {app.kubernetes.io/part-of: htnlift}}
  policyTypes: [Ingress, Egress]
  ingress:
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/part-of: htnlift}}}]
    - from: [{podSelector: {matchLabels: {app.kubernetes.io/name: prometheus}}, namespaceSelector: {}}]
      ports:
        - {protocol: TCP, port: 9101}
        - {protocol: TCP, port: 9102}
        - {protocol: TCP, port: 9103}
        - {protocol: TCP, port: 9104}
        - {protocol: TCP, port: 9105}
  egress:
    - to: [{podSelector: {matchLabels: {app.kubernetes.io/part-of: htnlift}}}]
    - to: [{namespaceSelector: {}, podSelector: {matchLabels: {k8s-app: kube-dns}}}]
      ports: [{protocol: UDP, port: 53}, {protocol: TCP, port: 53}]
