# docker compose -f deploy/compose.yaml up -d   (needs a Docker engine; not available on the dev machines)
# Ports are published on the host's loopback only; Prometheus scrapes every service's /metrics.
x-build: &build
  context: ..
  dockerfile: deploy/docker/Dockerfile
x-service: &service
  restart: unless-stopped
  depends_on: [zenoh]
  volumes:
    - ${HTNLIFT_ALFRED_DIR:-../../shared/alfred}:/data/alfred:ro
    - htnlift-state:/var/lib/htnlift

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports: ["127.0.0.1:7447:7447"]

  llm:
    <<: *service
    build: {<<: *build, target: llm}
    environment: {HTNLIFT_LLM__HOST: 0.0.0.0}
    ports: ["127.0.0.1:50051:50051", "127.0.0.1:9101:9101"]
    healthcheck: {test: ["CMD", "htnlift", "health", "llm"], interval: 10s, timeout: 5s, retries: 3, start_period: 60s}

  vision:
    <<: *service
    build: {<<: *build, target: vision}
    environment: {HTNLIFT_VISION__HOST: 0.0.0.0}
    ports: ["127.0.0.1:50052:50052", "127.0.0.1:9102:9102"]
    healthcheck: {test: ["CMD", "htnlift", "health", "vision"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}

  planner:
    <<: *service
    build: {<<: *build, target: planner}
    environment: {HTNLIFT_PLANNER__HOST: 0.0.0.0}
    ports: ["127.0.0.1:50053:50053", "127.0.0.1:9103:9103"]
    healthcheck: {test: ["CMD", "htnlift", "health", "planner"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}

  controller:
    <<: *service
    build: {<<: *build, target: controller}
    environment:
      HTNLIFT_CONTROLLER__HOST: 0.0.0.0
      HTNLIFT_LLM__ADDRESS: llm:50051
      HTNLIFT_VISION__ADDRESS: vision:50052
      HTNLIFT_PLANNER__ADDRESS: planner:50053
    ports: ["127.0.0.1:50054:50054", "127.0.0.1:9104:9104"]
    healthcheck: {test: ["CMD", "htnlift", "health", "controller"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}

  learner:
    <<: *service
    build: {<<: *build, target: learner}
    environment: {HTNLIFT_LEARNER__HOST: 0.0.0.0, HTNLIFT_LLM__ADDRESS: llm:50051}
    ports: ["127.0.0.1:50055:50055", "127.0.0.1:9105:9105"]
    healthcheck: {test: ["CMD", "htnlift", "health", "learner"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    volumes: ["./prometheus.yml:/etc/prometheus/prometheus.yml:ro"]
    ports: ["127.0.0.1:9090:9090"]

volumes:
  htnlift-state: {}
