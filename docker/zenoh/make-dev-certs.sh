#!/usr/bin/env bash
# Development certificates for the TLS profile (compose.tls.yaml): a throw-away CA and one
# mutual-TLS identity (certificate + key) per router, service and client. The router's
# access control (router-tls.json5) knows each identity by its certificate's common name.
#
#   bash docker/zenoh/make-dev-certs.sh [OUT_DIR] [ROUTER_NAME ...]
#
# OUT_DIR defaults to docker/zenoh/certs (kept out of images by .dockerignore and out of
# git by the .gitignore written into it). ROUTER_NAME defaults to "zenoh" (the compose
# service name); give one name per router host for a split deployment. Writes:
#
#   ca.pem, ca-key.pem            the development CA (its key stays here, 0600)
#   router-<NAME>/                a router: CN lensdff-router, names NAME, localhost, 127.0.0.1
#   perception/ distill/ planner/ evaluator/
#                                 a service: CN lensdff-<service>
#   client/                       a client that may query every verb: CN lensdff-client
#   reader/                       a read-only client (health, demo listing): CN lensdff-reader
#
# Each identity's folder (0700) holds ca.pem, cert.pem, key.pem (0600) and, for services
# and clients, client.json5: the zenoh config that LENSDFF_ZENOH_CONFIG names, with paths
# CERTS_DIR/<identity>/... CERTS_DIR is where OUT_DIR is seen from the process: /certs
# by default (compose.tls.yaml mounts each container's one folder at /certs/<identity>),
# or OUT_DIR's own absolute path for processes on this host.
# LENSDFF_CERTS_UID=10001 (run as root) hands the service and client folders to that uid,
# the services' user in the images, so a container can read its own key and only its own.
# Existing identities are kept; delete OUT_DIR to start again. Development only.
set -euo pipefail
umask 077

out_dir="${1:-$(dirname "$0")/certs}"
shift || true
routers=("$@")
[ ${#routers[@]} -gt 0 ] || routers=(zenoh)
certs_dir="${CERTS_DIR:-/certs}"
owner_uid="${LENSDFF_CERTS_UID:-}"
services=(perception distill planner evaluator)
clients=(client reader)

mkdir -p "$out_dir"
chmod 700 "$out_dir"
cd "$out_dir"
printf '*\n' > .gitignore

if [ ! -f ca.pem ]; then
    openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=lensdff-dev-ca" \
        -keyout ca-key.pem -out ca.pem 2>/dev/null
fi

# identity DIR CN USAGE SAN: a key and a certificate signed by the CA, in DIR.
identity() {
    local dir="$1" cn="$2" usage="$3" san="${4:-}"
    [ -f "$dir/cert.pem" ] && return 0
    mkdir -p "$dir"
    chmod 700 "$dir"
    openssl req -newkey rsa:2048 -nodes -subj "/CN=$cn" \
        -keyout "$dir/key.pem" -out "$dir/cert.csr" 2>/dev/null
    {
        echo "basicConstraints=CA:FALSE"
        echo "extendedKeyUsage=$usage"
        [ -z "$san" ] || echo "subjectAltName=$san"
    } > "$dir/cert.ext"
    openssl x509 -req -in "$dir/cert.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -days 365 -extfile "$dir/cert.ext" -out "$dir/cert.pem" 2>/dev/null
    rm -f "$dir/cert.csr" "$dir/cert.ext" ca.srl
    cp ca.pem "$dir/ca.pem"
}

# client_config DIR CN: the zenoh config of a service or client with DIR's identity.
client_config() {
    local at="$certs_dir/$1"
    cat > "$1/client.json5" <<JSON5
// A LensDFF client of the TLS router with the identity $2 (written by make-dev-certs.sh).
{
  transport: {
    link: {
      tls: {
        root_ca_certificate: "$at/ca.pem",
        enable_mtls: true,
        connect_certificate: "$at/cert.pem",
        connect_private_key: "$at/key.pem",
      },
    },
  },
}
JSON5
}

for name in "${routers[@]}"; do
    # serverAuth for the clients that connect to it, clientAuth for its links to routers.
    identity "router-$name" lensdff-router serverAuth,clientAuth \
        "DNS:$name,DNS:localhost,IP:127.0.0.1"
done
for name in "${services[@]}"; do
    identity "$name" "lensdff-$name" clientAuth
    client_config "$name" "lensdff-$name"
done
for name in "${clients[@]}"; do
    identity "$name" "lensdff-$name" clientAuth
    client_config "$name" "lensdff-$name"
done

# Owner-only everywhere: keys 0600, the rest readable by the owner of its folder only.
chmod 600 ca-key.pem ./*/key.pem
chmod 644 ca.pem ./*/cert.pem ./*/ca.pem
find . -name client.json5 -exec chmod 644 {} +
chmod 700 ./*/
if [ -n "$owner_uid" ]; then
    for name in "${services[@]}" "${clients[@]}"; do chown -R "$owner_uid" "$name"; done
fi
echo "wrote $(pwd): ca.pem; routers (CN lensdff-router): ${routers[*]}; ${services[*]} ${clients[*]}"
