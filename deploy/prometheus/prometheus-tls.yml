# prometheus.yml for a stack with tls.enabled: every /metrics is HTTPS and takes only a client
# certificate the stack's CA signed (mutual TLS). Mount the CA and a certificate for Prometheus
# (`htnlift certs DIR --hosts prometheus`, or the operator's) at /etc/htnlift-prometheus/tls/, and
# give each service's certificate its service name (`htnlift certs DIR --hosts
# stack=llm,vision,planner,controller,learner`), which the scrape verifies.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
rule_files: ["alerts.yml"]
scrape_configs:
  - job_name: htnlift-llm
    metrics_path: /metrics
    scheme: https
    tls_config:
      ca_file: /etc/htnlift-prometheus/tls/ca.pem
      cert_file: /etc/htnlift-prometheus/tls/prometheus.pem
      key_file: /etc/htnlift-prometheus/tls/prometheus.key
    static_configs: [{targets: ["llm:9101"], labels: {service: llm}}]
  - job_name: htnlift-vision
    metrics_path: /metrics
    scheme: https
    tls_config:
      ca_file: /etc/htnlift-prometheus/tls/ca.pem
      cert_file: /etc/htnlift-prometheus/tls/prometheus.pem
      key_file: /etc/htnlift-prometheus/tls/prometheus.key
    static_configs: [{targets: ["vision:9102"], labels: {service: vision}}]
  - job_name: htnlift-planner
    metrics_path: /metrics
    scheme: https
    tls_config:
      ca_file: /etc/htnlift-prometheus/tls/ca.pem
      cert_file: /etc/htnlift-prometheus/tls/prometheus.pem
      key_file: /etc/htnlift-prometheus/tls/prometheus.key
    static_configs: [{targets: ["planner:9103"], labels: {service: planner}}]
  - job_name: htnlift-controller
    metrics_path: /metrics
    scheme: https
    tls_config:
      ca_file: /etc/htnlift-prometheus/tls/ca.pem
      cert_file: /etc/htnlift-prometheus/tls/prometheus.pem
      key_file: /etc/htnlift-prometheus/tls/prometheus.key
    static_configs: [{targets: ["controller:9104"], labels: {service: controller}}]
  - job_name: htnlift-learner
    metrics_path: /metrics
    scheme: https
    tls_config:
      ca_file: /etc/htnlift-prometheus/tls/ca.pem
      cert_file: /etc/htnlift-prometheus/tls/prometheus.pem
      key_file: /etc/htnlift-prometheus/tls/prometheus.key
    static_configs: [{targets: ["learner:9105"], labels: {service: learner}}]
