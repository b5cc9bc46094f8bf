# The stack with host networking, for machines whose engine has no bridge (dockerd --bridge=none):
# every container shares the host's network and binds 127.0.0.1 only.
#   make images && make compose-up       (docker-compose -p htnlift -f deploy/compose.host.yaml up -d)
#   deploy/test-compose.sh               (brings it up, proves it, takes it down)
# Images come from `make images`; nothing is pulled. The state volume holds the learner's domain
# store and every cache, shared by all five services: a new version the learner writes is the
# one the planner loads, and caches (the trained parser) survive restarts.
x-alfred: &alfred ${ALFRED_DATA:-../../shared/alfred}:/data/alfred:ro
x-env: &env
  HTNLIFT_LEARNER__LEARN_ON_EMPTY_STORE: ${LEARN_ON_EMPTY_STORE:-true}  # a fresh volume gets the default domains
  HTNLIFT_BUS__CONNECT: tcp/127.0.0.1:7447
  HTNLIFT_LLM__HOST: 127.0.0.1
  HTNLIFT_VISION__HOST: 127.0.0.1
  HTNLIFT_PLANNER__HOST: 127.0.0.1
  HTNLIFT_CONTROLLER__HOST: 127.0.0.1
  HTNLIFT_LEARNER__HOST: 127.0.0.1
  HTNLIFT_LLM__ADDRESS: 127.0.0.1:50051
  HTNLIFT_VISION__ADDRESS: 127.0.0.1:50052
  HTNLIFT_PLANNER__ADDRESS: 127.0.0.1:50053
x-service: &service
  network_mode: host
  restart: unless-stopped
  depends_on: {router: {condition: service_healthy}}
  environment: *env
  volumes: [*alfred, "htnlift-state:/var/lib/htnlift"]
  stop_grace_period: 20s

services:
  router:
    image: htnlift/router:${HTNLIFT_VERSION:-0.1.0}
    network_mode: host
    restart: unless-stopped
    environment: {HTNLIFT_ROUTER__LISTEN: tcp/127.0.0.1:7447, HTNLIFT_BUS__CONNECT: tcp/127.0.0.1:7447}
    healthcheck: {test: ["CMD", "htnlift", "health", "router"], interval: 5s, timeout: 3s, retries: 3, start_period: 10s}
    mem_limit: 512m
    cpus: 2

  llm:
    <<: *service
    image: htnlift/llm:${HTNLIFT_VERSION:-0.1.0}
    healthcheck: {test: ["CMD", "htnlift", "health", "llm"], interval: 10s, timeout: 5s, retries: 3, start_period: 60s}
    mem_limit: 4g

  vision:
    <<: *service
    image: htnlift/vision:${HTNLIFT_VERSION:-0.1.0}
    healthcheck: {test: ["CMD", "htnlift", "health", "vision"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 4g

  planner:
    <<: *service
    image: htnlift/planner:${HTNLIFT_VERSION:-0.1.0}
    # the search: inprocess (the default), aries, panda (built into the image) or portfolio
    environment: {<<: *env, HTNLIFT_PLANNER__BACKEND: "${PLANNER_BACKEND:-inprocess}"}
    healthcheck: {test: ["CMD", "htnlift", "health", "planner"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 5g  # PANDA (planner.backend panda): 2 steps of planner.child_memory_mib

  controller:
    <<: *service
    image: htnlift/controller:${HTNLIFT_VERSION:-0.1.0}
    depends_on:
      router: {condition: service_healthy}
      llm: {condition: service_healthy}
      vision: {condition: service_healthy}
      planner: {condition: service_healthy}
    healthcheck: {test: ["CMD", "htnlift", "health", "controller"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 2g

  learner:
    <<: *service
    image: htnlift/learner:${HTNLIFT_VERSION:-0.1.0}
    healthcheck: {test: ["CMD", "htnlift", "health", "learner"], interval: 10s, timeout: 5s, retries: 3, start_period: 30s}
    mem_limit: 8g

  prometheus:
    image: htnlift/prometheus:${HTNLIFT_VERSION:-0.1.0}
    network_mode: host
    restart: unless-stopped
    command: ["/usr/bin/prometheus", "--config.file=/etc/htnlift-prometheus/host.yml", "--storage.tsdb.path=/prometheus",
              "--web.listen-address=127.0.0.1:9090"]
    volumes: ["prometheus-data:/prometheus"]
    mem_limit: 1g

volumes:
  htnlift-state: {}
  prometheus-data: {}
