#!/usr/bin/env bash
# A private CA and a server and a client certificate signed by it, for trying TLS and mTLS and
# for the tests (tests/security_test.cc). Not for production: use your organisation's CA or
# cert-manager there (docs/SECURITY.md).
#   bash scripts/make-dev-certs.sh DIR [NAME...]
# DIR gets ca.pem/ca.key, server.pem/server.key (subjectAltName: localhost, 127.0.0.1, ::1 and
# each NAME), client.pem/client.key (CN sm4depth-client). P-256 keys, valid for 30 days.
set -euo pipefail
dir="${1:?usage: make-dev-certs.sh DIR [NAME...]}"
shift
command -v openssl >/dev/null || { echo "make-dev-certs: openssl is not installed" >&2; exit 2; }
mkdir -p "$dir"
cd "$dir"
san="DNS:localhost,IP:127.0.0.1,IP:::1"
for name in "$@"; do san="$san,DNS:$name"; done
key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null; }
key ca.key
openssl req -x509 -new -key ca.key -sha256 -days 30 -subj "/CN=sm4depth dev CA $RANDOM$RANDOM" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
  -out ca.pem
sign() {  # NAME CN EXTENSIONS
  key "$1.key"
  openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
  printf '%s\n' "$3" >"$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days 30 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
sign server localhost "subjectAltName=$san
extendedKeyUsage=serverAuth
keyUsage=critical,digitalSignature"
sign client sm4depth-client "extendedKeyUsage=clientAuth
keyUsage=critical,digitalSignature"
rm -f ca.srl
chmod 600 ./*.key
echo "make-dev-certs: $PWD: ca.pem, server.pem/server.key ($san), client.pem/client.key"
