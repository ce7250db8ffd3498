#!/bin/sh
# Make the files the example configs of docs/zenoh/ point to (see SECURITY.md §3):
#   ca.pem ca-key.pem             a certificate authority of your own (keep ca-key.pem offline)
#   server.pem server-key.pem     the daemon's certificate, valid for the names in SAN
#   <name>.pem <name>-key.pem     one client certificate per NAME (mutual TLS; CN = NAME)
#
# usage: make-certs.sh DIR [SAN [NAME...]]
#   SAN: every address clients connect to, default "DNS:localhost,IP:127.0.0.1",
#        e.g. "DNS:planner.lab,IP:10.0.0.5"
# An existing CA in DIR is reused, so running it again only adds certificates.
set -eu
dir=${1:?usage: make-certs.sh DIR [SAN [NAME...]]}
san=${2:-DNS:localhost,IP:127.0.0.1}
[ $# -ge 2 ] && shift 2 || shift $#
days=${DAYS:-365}

mkdir -p "$dir"
cd "$dir"
umask 077  # private keys readable by their owner only

if [ ! -f ca.pem ]; then
    openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -days 3650 \
        -subj "/CN=magician-ca" -keyout ca-key.pem -out ca.pem \
        -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi

# sign NAME EXTENSIONS: NAME-key.pem and NAME.pem (CN=NAME), signed by the CA
sign() {
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:P-256 -nodes -subj "/CN=$1" \
        -keyout "$1-key.pem" -out "$1.csr" 2>/dev/null
    printf '%s\n' "$2" > "$1.ext"
    openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days "$days" \
        -extfile "$1.ext" -out "$1.pem" 2>/dev/null
    rm -f "$1.csr" "$1.ext"
}

sign server "subjectAltName=$san
basicConstraints=critical,CA:FALSE
extendedKeyUsage=serverAuth"
for name in "$@"; do
    sign "$name" "subjectAltName=DNS:$name
basicConstraints=critical,CA:FALSE
extendedKeyUsage=clientAuth"
done
chmod 644 ca.pem server.pem
echo "made in $dir: ca.pem server.pem server-key.pem${*:+ $(printf '%s.pem ' "$@")}"
