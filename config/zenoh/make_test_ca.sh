#!/usr/bin/env bash
# Make a local test CA and the certificates for router_mtls.json5 / client_mtls.json5.
#
#   config/zenoh/make_test_ca.sh DIR
#
# Writes into DIR (created if missing, mode 0700):
#   ca.pem ca.key               a self-signed CA ("amrbridge test CA"), 10 years
#   server.pem server.key       the router's certificate: CN=localhost, SAN DNS:localhost, IP:127.0.0.1
#   operator.pem operator.key   client certificate, CN=operator  (ACL subject "operator")
#   viewer.pem viewer.key       client certificate, CN=viewer    (ACL subject "viewer")
#   bridge.pem bridge.key       client certificate, CN=bridge    (ACL subject "bridge": the amrbridge service)
#
# Keys are EC P-256 in PKCS#8 PEM, readable by the owner only. Idempotent: a certificate that exists
# and verifies against the CA in DIR is kept; only missing or invalid ones are (re)made. A missing
# CA key makes a new CA, and then every certificate is re-issued. Offline: openssl only, no network.
#
# For tests and trials. A robot's real PKI keeps the CA key off the robot, issues one client
# certificate per person or station, and has an expiry/revocation plan (zenoh checks no CRL).
set -euo pipefail

if [[ $# -ne 1 || -z "$1" ]]; then
    echo "usage: $0 DIR" >&2
    exit 2
fi
command -v openssl >/dev/null || { echo "$0: openssl not found (apt-get install -y openssl)" >&2; exit 1; }

dir=$1
umask 077
mkdir -p "$dir"
chmod 700 "$dir"
cd "$dir"

# openssl req wants a config file; a minimal one of our own keeps the host's openssl.cnf out of it.
cnf=$(mktemp)
ext=$(mktemp)
trap 'rm -f "$cnf" "$ext"' EXIT
printf '[req]\ndistinguished_name = dn\nprompt = no\n[dn]\n' >"$cnf"

newkey() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

serial() {
    echo "0x$(openssl rand -hex 16)"
}

valid() {  # valid NAME: NAME.pem and NAME.key exist, the cert verifies against ca.pem, key matches cert
    [[ -s "$1.pem" && -s "$1.key" ]] || return 1
    openssl verify -CAfile ca.pem "$1.pem" >/dev/null 2>&1 || return 1
    [[ "$(openssl x509 -in "$1.pem" -noout -pubkey)" == "$(openssl pkey -in "$1.key" -pubout)" ]]
}

# --- CA -----------------------------------------------------------------------------------------
if [[ -s ca.key && -s ca.pem ]] && openssl verify -CAfile ca.pem ca.pem >/dev/null 2>&1; then
    echo "keeping CA $dir/ca.pem"
else
    echo "making CA $dir/ca.pem"
    for name in ca server operator viewer bridge; do rm -f "$name.pem" "$name.key"; done
    newkey ca.key
    openssl req -new -x509 -config "$cnf" -key ca.key -out ca.pem -days 3650 -set_serial "$(serial)" \
        -subj "/O=amrbridge/CN=amrbridge test CA" \
        -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -addext "subjectKeyIdentifier=hash"
fi

# --- leaf certificates --------------------------------------------------------------------------
issue() {  # issue NAME CN EKU [SAN]
    local name=$1 cn=$2 eku=$3 san=${4:-}
    if valid "$name"; then
        echo "keeping $dir/$name.pem (CN=$cn)"
        return
    fi
    echo "issuing $dir/$name.pem (CN=$cn)"
    newkey "$name.key"
    openssl req -new -config "$cnf" -key "$name.key" -subj "/O=amrbridge/CN=$cn" -out "$name.csr"
    {
        echo "basicConstraints=critical,CA:FALSE"
        echo "keyUsage=critical,digitalSignature"
        echo "extendedKeyUsage=$eku"
        echo "subjectKeyIdentifier=hash"
        echo "authorityKeyIdentifier=keyid"
        if [[ -n "$san" ]]; then echo "subjectAltName=$san"; fi
    } >"$ext"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca.key -set_serial "$(serial)" -days 825 \
        -extfile "$ext" -out "$name.pem" 2>/dev/null
    rm -f "$name.csr"
}

issue server localhost serverAuth "DNS:localhost,IP:127.0.0.1"
for who in operator viewer bridge; do
    issue "$who" "$who" clientAuth
done
for name in ca server operator viewer bridge; do
    chmod 600 "$name.key"
    chmod 644 "$name.pem"
done
