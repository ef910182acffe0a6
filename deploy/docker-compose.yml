# The LAP stack: a Zenoh router, planner-svc and switcher-svc as its clients; profiles add a local LLM
# server (`llm`), Qdrant for a fleet's shared experiences (`fleet`) and the ROS 2 / CARLA bridge (`ros2`).
# From this folder:
#   LAP_ADMIN_TOKEN=... docker compose up                        # rag policy, no language model
#   LAP_ADMIN_TOKEN=... LAP_SWITCHER_POLICY=llm docker compose --profile llm up
#   LAP_QDRANT_URL=http://qdrant:6334 docker compose --profile fleet up
#   docker compose --profile ros2 up                             # next to ROS 2 and the CARLA ROS bridge
# See README.md here for every setting.
name: lap

services:
  zenoh-router:
    image: eclipse/zenoh:1.10.2
    command: ["--config", "/etc/lap/zenoh/router.json5"]
    volumes:
      - ./zenoh:/etc/lap/zenoh:ro
    ports:
      - "7447:7447"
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
    depends_on:
      - zenoh-router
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
    depends_on:
      - zenoh-router
    restart: unless-stopped
    stop_signal: SIGTERM

  llm:
    profiles: ["llm"]
    image: ghcr.io/ggml-org/llama.cpp:server
    command: ["-m", "/models/model.gguf", "--host", "0.0.0.0", "--port", "8080", "-t", "2"]
    volumes:
      - ${LAP_LLM_MODELS:-./models}:/models:ro
    restart: unless-stopped

  qdrant:
    profiles: ["fleet"]
    # The server release of the client the switcher is built with (qdrant-client 1.20); gRPC on 6334,
    # reached on the stack's network only.
    image: qdrant/qdrant:v1.20.0
    volumes:
      - qdrant:/qdrant/storage
    restart: unless-stopped

  ros2-bridge:
    profiles: ["ros2"]
    image: eclipse/zenoh-bridge-ros2dds:1.10.2
    # On the host network (DDS discovery needs it), where the router is the published port.
    command: ["-e", "tcp/127.0.0.1:7447", "--no-multicast-scouting"]
    network_mode: host
    depends_on:
      - zenoh-router
    restart: unless-stopped

volumes:
  experiences:
  qdrant:
