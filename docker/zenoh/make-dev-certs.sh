#!/usr/bin/env bash
# Development certificates for the TLS router (compose.tls.yaml): a throw-away CA, a router
# certificate signed by it, and a credentials file for user/password authentication.
#
#   bash docker/zenoh/make-dev-certs.sh [OUT_DIR] [ROUTER_NAME ...]
#
# OUT_DIR defaults to docker/zenoh/certs (kept out of images by .dockerignore). ROUTER_NAME
# defaults to "zenoh" (the compose service name) and "localhost"; give your host names for
# a split deployment. Writes ca.pem, router-cert.pem, router-key.pem, credentials.txt (the
# router's user:password dictionary) and client.json5 (a client's zenoh config: the CA and
# the "lensdff" user's password; LENSDFF_ZENOH_CONFIG points at it). The paths inside
# client.json5 are CERTS_DIR (default /certs, where compose.tls.yaml mounts OUT_DIR).
# Development only: the CA key is left beside the certificates.
set -euo pipefail

out_dir="${1:-$(dirname "$0")/certs}"
shift || true
names=("$@")
[ ${#names[@]} -gt 0 ] || names=(zenoh localhost)

mkdir -p "$out_dir"
cd "$out_dir"

san="DNS:${names[0]}"
for name in "${names[@]:1}"; do san="$san,DNS:$name"; done
san="$san,IP:127.0.0.1"

openssl req -x509 -newkey rsa:2048 -nodes -days 365 -subj "/CN=lensdff-dev-ca" \
    -keyout ca-key.pem -out ca.pem 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=${names[0]}" \
    -keyout router-key.pem -out router.csr 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n' \
    "$san" > router.ext
openssl x509 -req -in router.csr -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 365 \
    -extfile router.ext -out router-cert.pem 2>/dev/null
rm -f router.csr router.ext ca.srl

# user:password lines, one per client; the router reads this file (router-tls.json5).
if [ ! -f credentials.txt ]; then
    for user in router lensdff; do
        printf '%s:%s\n' "$user" "$(openssl rand -hex 16)" >> credentials.txt
    done
fi
lensdff_password="$(sed -n 's/^lensdff://p' credentials.txt)"
certs_dir="${CERTS_DIR:-/certs}"
cat > client.json5 <<JSON5
// A LensDFF client of the TLS router (written by make-dev-certs.sh).
{
  transport: {
    link: { tls: { root_ca_certificate: "$certs_dir/ca.pem" } },
    auth: { usrpwd: { user: "lensdff", password: "$lensdff_password" } },
  },
}
JSON5
chmod 600 ca-key.pem router-key.pem credentials.txt
# The services run as uid 10001 and read ca.pem and client.json5; the router (root in its
# image) alone reads the key and the dictionary.
chmod 644 ca.pem router-cert.pem client.json5
echo "wrote $(pwd): ca.pem router-cert.pem router-key.pem credentials.txt client.json5 (SAN $san)"
