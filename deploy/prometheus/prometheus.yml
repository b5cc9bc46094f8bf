# Scrapes every htnlift service's /metrics by service name (compose with a bridge network; see
# deploy/k8s for pods). host.yml is the same for host networking, where everything is 127.0.0.1.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
rule_files: ["alerts.yml"]
scrape_configs:
  - job_name: htnlift-llm
    metrics_path: /metrics
    static_configs: [{targets: ["llm:9101"], labels: {service: llm}}]
  - job_name: htnlift-vision
    metrics_path: /metrics
    static_configs: [{targets: ["vision:9102"], labels: {service: vision}}]
  - job_name: htnlift-planner
    metrics_path: /metrics
    static_configs: [{targets: ["planner:9103"], labels: {service: planner}}]
  - job_name: htnlift-controller
    metrics_path: /metrics
    static_configs: [{targets: ["controller:9104"], labels: {service: controller}}]
  - job_name: htnlift-learner
    metrics_path: /metrics
    static_configs: [{targets: ["learner:9105"], labels: {service: learner}}]
