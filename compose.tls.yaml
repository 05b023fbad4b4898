# Override: TLS and user/password authentication between every client and the router.
#
#   bash docker/zenoh/make-dev-certs.sh       # once: docker/zenoh/certs/ (development CA)
#   docker compose -f compose.yaml -f compose.tls.yaml up -d
#
# TORCH_INDEX_URL must be set for every command, as for compose.yaml alone (its header).
#
# The router takes only tls/ connections with a user:password from certs/credentials.txt;
# each service reads the CA and its password from /certs/client.json5 (LENSDFF_ZENOH_CONFIG).
# HTTP (REST plugin) has no authentication, so it listens on the router container's
# loopback only (for its health check) and port 8000 is not published.
# `!override` needs Docker Compose 2.24.4 or later.
x-tls-client: &tls-client
  environment: &tls-environment
    LENSDFF_ZENOH_CONNECT: tls/zenoh:7447
    LENSDFF_ZENOH_CONFIG: /certs/client.json5
  volumes:
    - ./docker/zenoh/certs:/certs:ro

services:
  zenoh:
    command: ["-c", "/etc/zenoh/router-tls.json5", "--rest-http-port", "127.0.0.1:8000"]
    volumes: !override
      - ./docker/zenoh/router-tls.json5:/etc/zenoh/router-tls.json5:ro
      - ./docker/zenoh/certs:/certs:ro
    ports: !override
      - "7447:7447"

  perception: *tls-client
  perception-gpu: *tls-client
  planner: *tls-client
  distill:
    environment: *tls-environment
    volumes:
      - demo-store:/data
      - ./docker/zenoh/certs:/certs:ro
  evaluator: *tls-client
