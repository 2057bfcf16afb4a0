# slr as five containers of one image: `docker compose up` (or docker-compose up).
# The router's 7447 is published so tools on this host can subscribe (SLR_ZENOH_CONNECT=
# tcp/127.0.0.1:7447 or zenoh-cli --connect tcp/127.0.0.1:7447); the analysis API is on :8000.
# Both bind to SLR_BIND (127.0.0.1: this host only; 0.0.0.0 opens them to the network).
# The SLR_* settings below can be set in the shell or an .env file beside this one (README).

x-slr: &slr
  image: ${SLR_IMAGE:-slr:latest}
  build:
    context: .
    args:
      BASE_IMAGE: ${SLR_BASE_IMAGE:-python:3.11-slim}
      TORCH_INDEX_URL: ${SLR_TORCH_INDEX_URL-https://download.pytorch.org/whl/cpu}
      BUILD_LABEL: ${SLR_BUILD_LABEL:-}
  restart: unless-stopped
  stop_grace_period: 10s
  tmpfs:
    - /tmp  # fresh on every start: a health file left by a killed process must not count
  volumes:
    - slr-data:/data

x-client-env: &client-env
  SLR_ZENOH_CONNECT: tcp/router:7447
  SLR_NAMESPACE: ${SLR_NAMESPACE:-slr}
  SLR_SIM_ID: ${SLR_SIM_ID:-sim0}
  SLR_LOG_LEVEL: ${SLR_LOG_LEVEL:-INFO}

# Each service touches SLR_HEALTH_FILE (set in the image) every 2 s while the router shows its
# liveliness token (analysis: and its API answers), so a check is a file age, not a new process.
# `slr health SERVICE` asks the same question from outside, for people.
x-healthcheck: &healthcheck
  test: ["CMD-SHELL", "find \"$$SLR_HEALTH_FILE\" -mmin -0.2 | grep -q ."]
  interval: 3s
  timeout: 3s
  retries: 5
  start_period: 120s

services:
  router:
    <<: *slr
    command: ["python", "-m", "services.router"]
    environment:
      SLR_ZENOH_LISTEN: tcp/0.0.0.0:7447
      SLR_NAMESPACE: ${SLR_NAMESPACE:-slr}
      SLR_LOG_LEVEL: ${SLR_LOG_LEVEL:-INFO}
    ports:
      - "${SLR_BIND:-127.0.0.1}:${SLR_ROUTER_PORT:-7447}:7447"
    healthcheck: *healthcheck

  perception:
    <<: *slr
    command: ["python", "-m", "services.perception"]
    environment:
      <<: *client-env
      SLR_REMAPPING: ${SLR_REMAPPING:-paper}
      SLR_PERCEPTION_RECONSTRUCT: ${SLR_PERCEPTION_RECONSTRUCT:-true}
      SLR_SHIPPED_MODELS: ${SLR_SHIPPED_MODELS:-true}
      SLR_TORCH_THREADS: ${SLR_TORCH_THREADS:-1}
    depends_on:
      router:
        condition: service_healthy
    healthcheck: *healthcheck

  control:
    <<: *slr
    command: ["python", "-m", "services.control"]
    environment:
      <<: *client-env
      SLR_REMAPPING: ${SLR_REMAPPING:-paper}
      SLR_SHIPPED_MODELS: ${SLR_SHIPPED_MODELS:-true}
      SLR_TORCH_THREADS: ${SLR_TORCH_THREADS:-1}
    depends_on:
      router:
        condition: service_healthy
    healthcheck: *healthcheck

  simulator:
    <<: *slr
    command: ["python", "-m", "services.simulator"]
    environment:
      <<: *client-env
      SLR_SIM_TOWN: ${SLR_SIM_TOWN:-Town01}
      SLR_SIM_WEATHERS: ${SLR_SIM_WEATHERS:-1}
      SLR_SIM_SEED: ${SLR_SIM_SEED:-0}
      SLR_SIM_SIZE: ${SLR_SIM_SIZE:-200x88}
      SLR_SIM_RATE_HZ: ${SLR_SIM_RATE_HZ:-10}
      SLR_SIM_CLOSED_LOOP: ${SLR_SIM_CLOSED_LOOP:-true}
      SLR_SIM_STEER_TIMEOUT_S: ${SLR_SIM_STEER_TIMEOUT_S:-0.5}
      SLR_SIM_SPEED_MPS: ${SLR_SIM_SPEED_MPS:-6}
      SLR_SIM_EPISODE_FRAMES: ${SLR_SIM_EPISODE_FRAMES:-600}
      SLR_SIM_DRIVER_WAIT_S: ${SLR_SIM_DRIVER_WAIT_S:-30}
    depends_on:
      perception:
        condition: service_healthy
      control:
        condition: service_healthy
    healthcheck: *healthcheck

  analysis:
    <<: *slr
    command: ["python", "-m", "services.analysis"]
    environment:
      <<: *client-env
      SLR_API_HOST: 0.0.0.0
      SLR_API_PORT: 8000  # inside the container; SLR_API_PORT on the host picks the published one
      # The API refuses to serve beyond loopback without a token. Inside the container it must
      # bind 0.0.0.0 for the published port to reach it, so it is told where that port is
      # published (SLR_BIND) and judges that: with the default 127.0.0.1 the stack starts
      # without a token; SLR_BIND=0.0.0.0 needs SLR_API_TOKEN (or SLR_API_INSECURE=1).
      SLR_API_PUBLISHED_HOST: ${SLR_BIND:-127.0.0.1}
      SLR_API_TOKEN: ${SLR_API_TOKEN:-}  # empty: no token
      SLR_API_INSECURE: ${SLR_API_INSECURE:-false}
      SLR_API_CORS_ORIGINS: ${SLR_API_CORS_ORIGINS:-}  # empty: CORS closed
    ports:
      - "${SLR_BIND:-127.0.0.1}:${SLR_API_PORT:-8000}:8000"
    depends_on:
      router:
        condition: service_healthy
    healthcheck: *healthcheck

volumes:
  slr-data:
