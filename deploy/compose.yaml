# The stack on a bridge network (an engine with its default bridge; a registry not needed):
#   make images && HTNLIFT_COMPOSE=bridge make compose-up
# Services reach the router and each other by service name; ports are published on the host's
# loopback only. Machines without a bridge use compose.host.yaml (the default of make compose-up).
# The state volume holds the learner's domain store and every cache, shared by all five services.
x-alfred: &alfred ${ALFRED_DATA:-../../shared/alfred}:/data/alfred:ro
x-service: &service
  restart: unless-stopped
  depends_on: {zenoh: {condition: service_healthy}}
  volumes: [*alfred, "htnlift-state:/var/lib/htnlift"]
  stop_grace_period: 20s

services:
  zenoh:
    image: htnlift/router:${HTNLIFT_VERSION:-0.1.0}
    restart: unless-stopped
    environment: {HTNLIFT_ROUTER__LISTEN: tcp/0.0.0.0:7447, HTNLIFT_BUS__CONNECT: tcp/127.0.0.1:7447}
    ports: ["127.0.0.1:7447:7447"]
    healthcheck: {test: ["CMD", "htnlift", "health", "router"], interval: 5s, timeout: 3s, retries: 3, start_period: 10s}
    mem_limit: 512m
    cpus: 2

  llm:
    <<: *service
    image: htnlift/llm:${HTNLIFT_VERSION:-0.1.0}
    environment: {HTNLIFT_LLM__HOST: 0.0.0.0}
    ports: ["127.0.0.1:50051:50051", "127.0.0.1:9101:9101"]
    healthcheck: {test: ["CMD", "htnlift", "health", "llm"], interval: 10s, timeout: 5s, retries: 3, start_period: 60s}
    mem_limit: 4g

  vision:
    <<: *service
    image: htnlift/vision:${HTNLIFT_VERSION:-0.1.0}
    environment: {HTNLIFT_VISION__HOST: 0.0.0.0}
    ports: ["127.0.0.1:50052:50052", "127.0.0.1:9102:9102"]
    healthcheck: {test: ["CMD", "htnlift", "health", "vision"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 4g

  planner:
    <<: *service
    image: htnlift/planner:${HTNLIFT_VERSION:-0.1.0}
    # the search: inprocess (the default), aries, panda (built into the image) or portfolio
    environment: {HTNLIFT_PLANNER__HOST: 0.0.0.0, HTNLIFT_PLANNER__BACKEND: "${PLANNER_BACKEND:-inprocess}"}
    ports: ["127.0.0.1:50053:50053", "127.0.0.1:9103:9103"]
    healthcheck: {test: ["CMD", "htnlift", "health", "planner"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 5g  # PANDA (planner.backend panda): 2 steps of planner.child_memory_mib

  controller:
    <<: *service
    image: htnlift/controller:${HTNLIFT_VERSION:-0.1.0}
    depends_on:
      zenoh: {condition: service_healthy}
      llm: {condition: service_healthy}
      vision: {condition: service_healthy}
      planner: {condition: service_healthy}
    environment:
      HTNLIFT_CONTROLLER__HOST: 0.0.0.0
      HTNLIFT_LLM__ADDRESS: llm:50051
      HTNLIFT_VISION__ADDRESS: vision:50052
      HTNLIFT_PLANNER__ADDRESS: planner:50053
    ports: ["127.0.0.1:50054:50054", "127.0.0.1:9104:9104"]
    healthcheck: {test: ["CMD", "htnlift", "health", "controller"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 2g

  learner:
    <<: *service
    image: htnlift/learner:${HTNLIFT_VERSION:-0.1.0}
    environment:  # a fresh volume gets the default domains on the first start
      HTNLIFT_LEARNER__HOST: 0.0.0.0
      HTNLIFT_LLM__ADDRESS: llm:50051
      HTNLIFT_LEARNER__LEARN_ON_EMPTY_STORE: ${LEARN_ON_EMPTY_STORE:-true}
    ports: ["127.0.0.1:50055:50055", "127.0.0.1:9105:9105"]
    healthcheck: {test: ["CMD", "htnlift", "health", "learner"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 8g

  prometheus:
    image: htnlift/prometheus:${HTNLIFT_VERSION:-0.1.0}
    restart: unless-stopped
    volumes: ["prometheus-data:/prometheus"]
    ports: ["127.0.0.1:9090:9090"]
    mem_limit: 1g

volumes:
  htnlift-state: {}
  prometheus-data: {}
