# The LAP stack: a Zenoh router, planner-svc and switcher-svc as its clients; profiles add a local LLM
# server (`llm`), Qdrant for a fleet's shared experiences (`fleet`), the ROS 2 / CARLA bridge (`ros2`) and
# Prometheus scraping both services (`observe`).
# From this folder:
#   LAP_ADMIN_TOKEN=... docker compose up                        # rag policy, no language model
#   LAP_ADMIN_TOKEN=... LAP_SWITCHER_POLICY=llm docker compose --profile llm up
#   LAP_QDRANT_URL=http://qdrant:6334 docker compose --profile fleet up
#   docker compose --profile ros2 up                             # next to ROS 2 and the CARLA ROS bridge
#   docker compose --profile observe up                          # Prometheus on http://127.0.0.1:9090
# Every service has a healthcheck, and each waits for what it needs to be healthy. The router is published
# on the host's loopback only; README.md here says how to open it to a simulator elsewhere, and every
# setting.
name: lap

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/lap/zenoh/router.json5"]
    volumes:
      - ./zenoh:/etc/lap/zenoh:ro
    ports:
      # The host's loopback only: the ROS 2 bridge (host network) and local tools reach it.
      - "127.0.0.1:7447:7447"
    healthcheck:
      # The router's REST plugin, on the container's loopback (router.json5); busybox's wget.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/**"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  planner:
    build:
      context: ..
      dockerfile: deploy/planner-svc.Dockerfile
    command: ["--config", "/etc/lap/config/planner.json"]
    environment:
      LAP_VEHICLE: ${LAP_VEHICLE:-ego}
      LAP_CARLA_ROLE: ${LAP_CARLA_ROLE:-}
      # A CPU for the control thread alone (empty: none); the container needs another for the rest.
      LAP_CONTROL_CPU: ${LAP_CONTROL_CPU:-}
    volumes:
      - ./config:/etc/lap/config:ro
      - ./zenoh:/etc/lap/zenoh:ro
    healthcheck:
      # Its own status over the router (published whatever the inputs).
      test: ["CMD", "planner-svc", "--config", "/etc/lap/config/planner.json", "--probe"]
      interval: 10s
      timeout: 8s
      retries: 5
      start_period: 10s
    depends_on:
      zenoh-router:
        condition: service_healthy
    restart: unless-stopped
    stop_signal: SIGTERM

  switcher:
    build:
      context: ..
      dockerfile: deploy/switcher-svc.Dockerfile
    command: ["--config", "/etc/lap/config/switcher.json"]
    environment:
      LAP_SWITCHER_POLICY: ${LAP_SWITCHER_POLICY:-rag}
      LAP_ADMIN_TOKEN: ${LAP_ADMIN_TOKEN:-}
      # The experience index in Qdrant (the `fleet` profile's: http://qdrant:6334); empty: in process.
      LAP_QDRANT_URL: ${LAP_QDRANT_URL:-}
    volumes:
      - ./config:/etc/lap/config:ro
      - ./zenoh:/etc/lap/zenoh:ro
      - experiences:/var/lib/lap
    ports:
      # The admin endpoint, on the host's loopback only.
      - "127.0.0.1:8090:8090"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8090/healthz"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    depends_on:
      zenoh-router:
        condition: service_healthy
      # Only in the profiles that run them: compose leaves out what no running service is.
      qdrant:
        condition: service_healthy
        required: false
      llm:
        condition: service_healthy
        required: false
    restart: unless-stopped
    stop_signal: SIGTERM

  llm:
    profiles: ["llm"]
    image: ghcr.io/ggml-org/llama.cpp:server
    command: ["-m", "/models/model.gguf", "--host", "0.0.0.0", "--port", "8080", "-t", "2"]
    volumes:
      - ${LAP_LLM_MODELS:-./models}:/models:ro
    healthcheck:
      # llama.cpp's server image has curl; /health is 200 once the model is loaded.
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:8080/health"]
      interval: 5s
      timeout: 3s
      retries: 30
      start_period: 30s
    restart: unless-stopped

  qdrant:
    profiles: ["fleet"]
    # The server release of the client the switcher is built with (qdrant-client 1.20); gRPC on 6334,
    # reached on the stack's network only.
    image: qdrant/qdrant:v1.20.0
    volumes:
      - qdrant:/qdrant/storage
    healthcheck:
      # The image has bash but no curl or wget: /readyz over bash's /dev/tcp.
      test:
        - CMD
        - bash
        - -c
        - exec 3<>/dev/tcp/127.0.0.1/6333 && printf 'GET /readyz HTTP/1.0\r\n\r\n' >&3 && head -n 1 <&3 | grep -q ' 200 '
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  ros2-bridge:
    profiles: ["ros2"]
    image: eclipse/zenoh-bridge-ros2dds:1.10.2
    # On the host network (DDS discovery needs it), where the router is the published port.
    command: ["-e", "tcp/127.0.0.1:7447", "--no-multicast-scouting", "--rest-http-port", "127.0.0.1:8001"]
    network_mode: host
    healthcheck:
      # Its REST plugin, on the host's loopback; busybox's wget.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8001/@/**"]
      interval: 5s
      timeout: 3s
      retries: 10
    depends_on:
      zenoh-router:
        condition: service_healthy
    restart: unless-stopped

  prometheus:
    profiles: ["observe"]
    # The release line the tests run (Debian's 2.42); it scrapes both services on the stack's network.
    image: prom/prometheus:v2.42.0
    command: ["--config.file=/etc/lap/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
    volumes:
      - ./prometheus:/etc/lap/prometheus:ro
      - metrics:/prometheus
    ports:
      # Its UI and query API, on the host's loopback only.
      - "127.0.0.1:9090:9090"
    healthcheck:
      # Its readiness endpoint; busybox's wget.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 5s
      timeout: 3s
      retries: 10
    depends_on:
      planner:
        condition: service_healthy
      switcher:
        condition: service_healthy
    restart: unless-stopped

volumes:
  experiences:
  qdrant:
  metrics:
