# Override: mutual TLS with one identity per service, and the router's access control.
#
#   sudo LENSDFF_CERTS_UID=10001 bash docker/zenoh/make-dev-certs.sh  # once: docker/zenoh/certs/
#   docker compose -f compose.yaml -f compose.tls.yaml up -d
#
# TORCH_INDEX_URL must be set for every command, as for compose.yaml alone (its header).
#
# The router (docker/zenoh/router-tls.json5) takes only tls/ connections whose client
# certificate the development CA signed; the certificate's common name is the identity
# its access control knows: a service may declare queryables only under
# lensdff/<its own name>/**, a client may only query. Each container mounts its own
# identity folder alone (certificate, key, CA, client.json5) at /certs/<identity>, and
# LENSDFF_ZENOH_CONFIG names that client.json5. LENSDFF_CERTS_UID=10001 gives the folders
# to the services' user in the images, so each key stays 0600.
# Port 7447 is published on every interface: mutual TLS authenticates every client.
# HTTP (REST plugin) has no authentication, and access control does not see its queries,
# so it listens on the router container's loopback only (for its health check) and port
# 8000 is not published. `!override` needs Docker Compose 2.24.4 or later.
x-tls-environment: &tls-environment
  LENSDFF_ZENOH_CONNECT: tls/zenoh:7447

services:
  zenoh:
    command: ["-c", "/etc/zenoh/router-tls.json5", "--rest-http-port", "127.0.0.1:8000"]
    volumes: !override
      - ./docker/zenoh/router-tls.json5:/etc/zenoh/router-tls.json5:ro
      - ./docker/zenoh/certs/router-zenoh:/certs/router:ro
    ports: !override
      - "7447:7447"

  perception:
    environment:
      <<: *tls-environment
      LENSDFF_ZENOH_CONFIG: /certs/perception/client.json5
    volumes:
      - ./docker/zenoh/certs/perception:/certs/perception:ro
  perception-gpu:
    environment:
      <<: *tls-environment
      LENSDFF_ZENOH_CONFIG: /certs/perception/client.json5
    volumes:
      - ./docker/zenoh/certs/perception:/certs/perception:ro
  distill:
    environment:
      <<: *tls-environment
      LENSDFF_ZENOH_CONFIG: /certs/distill/client.json5
    volumes:
      - demo-store:/data
      - ./docker/zenoh/certs/distill:/certs/distill:ro
  planner:
    environment:
      <<: *tls-environment
      LENSDFF_ZENOH_CONFIG: /certs/planner/client.json5
    volumes:
      - ./docker/zenoh/certs/planner:/certs/planner:ro
  planner-gpu:
    environment:
      <<: *tls-environment
      LENSDFF_ZENOH_CONFIG: /certs/planner/client.json5
    volumes:
      - ./docker/zenoh/certs/planner:/certs/planner:ro
  evaluator:
    environment:
      <<: *tls-environment
      LENSDFF_ZENOH_CONFIG: /certs/evaluator/client.json5
    volumes:
      - ./docker/zenoh/certs/evaluator:/certs/evaluator:ro
