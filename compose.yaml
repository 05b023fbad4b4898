# The stack on one host: a Zenoh router (zenohd, REST plugin on :8000) and the four services
# as Zenoh clients of it. Multicast scouting does not cross the Docker bridge, so every
# service connects to tcp/zenoh:7447 explicitly. docs/deployment.md explains every part;
# tests/deploy/ checks this file and runs its environment without Docker.
#
#   docker compose up -d                                    # CPU stack
#   docker compose --profile gpu up -d --scale perception=0 --scale planner=0
#                                    # perception and the planner on the GPU instead
#   docker compose -f compose.yaml -f compose.tls.yaml up -d  # mutual TLS + access control
#
# Secure by default: both ports are published on the host's loopback only, and the
# services refuse writes over HTTP (LENSDFF_HTTP_ACCESS, default read). Other hosts reach
# the stack through the TLS profile (docs/deployment.md, "What each profile protects").
#
# TORCH_INDEX_URL (a CPU wheel index of PyTorch, or a mirror of one) must be set, in the
# shell or in a .env file next to this one: pip's default index serves a CUDA build of torch
# on x86_64 Linux, which the CPU images' variant check would refuse only after a multi-GB
# download. Compose interpolates the whole file for every command, so `ps`, `logs` and
# `down` stop with the same message when it is unset; any value does for commands that do
# not build (docs/deployment.md).
x-build: &build
  context: .
  dockerfile: docker/Dockerfile
  args:
    TORCH_VARIANT: cpu
    TORCH_INDEX_URL: ${TORCH_INDEX_URL:?set it to a CPU wheel index of PyTorch, docs/deployment.md}

x-service: &service
  restart: unless-stopped
  environment: &environment
    LENSDFF_ZENOH_CONNECT: tcp/zenoh:7447
    LENSDFF_PREFIX: ${LENSDFF_PREFIX:-lensdff}
  depends_on:
    zenoh:
      condition: service_healthy

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5", "--rest-http-port", "8000"]
    volumes:
      - ./docker/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      # This host only: plain TCP and HTTP have no authentication.
      - "127.0.0.1:7447:7447"  # Zenoh clients from outside the stack
      - "127.0.0.1:8000:8000"  # HTTP through the REST plugin (reads only, see above)
    restart: unless-stopped
    healthcheck:
      # The router answers its own admin space over REST once it is up (busybox wget).
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
      interval: 5s
      timeout: 3s
      retries: 12

  perception:
    <<: *service
    image: lensdff-perception:cpu
    build:
      <<: *build
      target: perception
    healthcheck:
      test: ["CMD", "lensdff-health", "perception", "--timeout-s", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 120s

  # The gpu profile: perception with the CUDA build of torch on one NVIDIA GPU. Set
  # TORCH_CUDA_INDEX_URL to a CUDA wheel index of PyTorch before building. Empty, pip's
  # default index is used: on x86_64 Linux it serves a CUDA build (for the CUDA version
  # PyTorch chose), which the variant check accepts. Not required with `:?`, since that
  # would stop every command of this file, CPU-only ones included, when it is unset.
  perception-gpu:
    <<: *service
    profiles: [gpu]
    image: lensdff-perception:cuda
    environment:
      <<: *environment
      LENSDFF_DEVICE: cuda  # perception's torch device
    build:
      <<: *build
      target: perception
      args:
        TORCH_VARIANT: cuda
        TORCH_INDEX_URL: ${TORCH_CUDA_INDEX_URL:-}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "lensdff-health", "perception", "--timeout-s", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 120s

  distill:
    <<: *service
    image: lensdff-distill:cpu
    build:
      <<: *build
      target: distill
    volumes:
      - demo-store:/data  # LENSDFF_HOME in the image: the demo store survives restarts
    healthcheck:
      test: ["CMD", "lensdff-health", "distill", "--timeout-s", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s

  planner:
    <<: *service
    image: lensdff-planner:cpu
    build:
      <<: *build
      target: planner
    healthcheck:
      test: ["CMD", "lensdff-health", "planner", "--timeout-s", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s

  # The gpu profile's planner: the optimisation on the GPU (LENSDFF_PLANNER_DEVICE), the
  # same CUDA build of torch as perception-gpu's.
  planner-gpu:
    <<: *service
    profiles: [gpu]
    image: lensdff-planner:cuda
    environment:
      <<: *environment
      LENSDFF_PLANNER_DEVICE: cuda  # the planner's torch device
    build:
      <<: *build
      target: planner
      args:
        TORCH_VARIANT: cuda
        TORCH_INDEX_URL: ${TORCH_CUDA_INDEX_URL:-}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "lensdff-health", "planner", "--timeout-s", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s

  evaluator:
    <<: *service
    image: lensdff-evaluator:cpu
    build:
      <<: *build
      target: evaluator
    environment:
      <<: *environment
      LENSDFF_EVAL_WORKERS: ${LENSDFF_EVAL_WORKERS:-2}  # PyBullet trial processes
    healthcheck:
      test: ["CMD", "lensdff-health", "evaluator", "--timeout-s", "3"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s

volumes:
  demo-store:
