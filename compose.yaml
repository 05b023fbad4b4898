# The stack on one host: a Zenoh router (with the REST plugin on :8000) and the four
# services as Zenoh clients of it. Multicast scouting does not cross the Docker bridge,
# so every service connects to tcp/zenoh:7447 explicitly.
x-service: &service
  build:
    context: .
    dockerfile: docker/Dockerfile
  restart: unless-stopped
  environment:
    LENSDFF_ZENOH_CONNECT: tcp/zenoh:7447
    LENSDFF_PREFIX: ${LENSDFF_PREFIX:-lensdff}
  depends_on:
    zenoh:
      condition: service_healthy

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["--rest-http-port", "8000"]
    ports:
      - "7447:7447"
      - "8000:8000"
    restart: unless-stopped
    healthcheck:
      # The router answers its own admin space over REST once it is up (busybox wget).
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/local/router"]
      interval: 5s
      timeout: 3s
      retries: 12

  perception:
    <<: *service
    build: {context: ., dockerfile: docker/Dockerfile, target: perception}

  distill:
    <<: *service
    build: {context: ., dockerfile: docker/Dockerfile, target: distill}
    volumes:
      - demo-store:/data

  planner:
    <<: *service
    build: {context: ., dockerfile: docker/Dockerfile, target: planner}

  evaluator:
    <<: *service
    build: {context: ., dockerfile: docker/Dockerfile, target: evaluator}

volumes:
  demo-store:
