# Scrapes every htnlift service's /metrics on the host's loopback (host networking: compose.host.yaml,
# or a stack started by `make up`). prometheus.yml is the same by service name.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
rule_files: ["alerts.yml"]
scrape_configs:
  - job_name: htnlift-llm
    metrics_path: /metrics
    static_configs: [{targets: ["127.0.0.1:9101"], labels: {service: llm}}]
  - job_name: htnlift-vision
    metrics_path: /metrics
    static_configs: [{targets: ["127.0.0.1:9102"], labels: {service: vision}}]
  - job_name: htnlift-planner
    metrics_path: /metrics
    static_configs: [{targets: ["127.0.0.1:9103"], labels: {service: planner}}]
  - job_name: htnlift-controller
    metrics_path: /metrics
    static_configs: [{targets: ["127.0.0.1:9104"], labels: {service: controller}}]
  - job_name: htnlift-learner
    metrics_path: /metrics
    static_configs: [{targets: ["127.0.0.1:9105"], labels: {service: learner}}]
