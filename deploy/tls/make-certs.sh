#!/bin/sh
# Make a private CA and certificates signed by it, for distributed's TLS (mutual TLS).
#
#   deploy/tls/make-certs.sh OUTDIR [NAME [SUBJECT_ALT_NAMES]]
#
#   OUTDIR             folder for the files (created, mode 700)
#   NAME               certificate name: writes NAME-cert.pem, NAME-key.pem and NAME-tls.json
#                      (the file for `depfusion --tls-config`); default: one certificate for
#                      each role, scheduler, worker and client, each with its own key
#   SUBJECT_ALT_NAMES  default "DNS:localhost,IP:127.0.0.1"; e.g. "DNS:scheduler,DNS:login01"
#
# The CA (ca.pem, ca-key.pem) is made on the first call and reused after, so
# running it again with another NAME gives another certificate from the same CA
# (one per machine or role). Keep ca-key.pem off the cluster: the workers,
# scheduler and clients need only ca.pem and their own cert and key.
# Needs the openssl command (OpenSSL 1.1.1 or newer). Keys are EC P-256.
set -eu

if [ $# -lt 1 ] || [ $# -gt 3 ]; then
    sed -n '4,12p' "$0" >&2
    exit 2
fi
OUT=$1
NAMES=${2:-scheduler worker client}
SAN=${3:-DNS:localhost,IP:127.0.0.1}
DAYS=${DAYS:-365}

for NAME in $NAMES; do
    case $NAME in
        *[!A-Za-z0-9._-]* | "") echo "make-certs.sh: NAME = '$NAME': use letters, digits, . _ -" >&2; exit 2 ;;
    esac
done

umask 077
mkdir -p "$OUT"
cd "$OUT"

if [ ! -f ca.pem ] || [ ! -f ca-key.pem ]; then
    openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -days "$DAYS" -subj "/CN=depfusion cluster CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" \
        -keyout ca-key.pem -out ca.pem 2>/dev/null
fi

for NAME in $NAMES; do
    openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
        -subj "/CN=depfusion $NAME" -keyout "$NAME-key.pem" -out "$NAME.csr" 2>/dev/null
    printf '%s\n' \
        "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=$SAN" > "$NAME.ext"
    openssl x509 -req -in "$NAME.csr" -CA ca.pem -CAkey ca-key.pem \
        -set_serial "0x$(openssl rand -hex 16)" -days "$DAYS" \
        -extfile "$NAME.ext" -out "$NAME-cert.pem" 2>/dev/null
    rm -f "$NAME.csr" "$NAME.ext"

    cat > "$NAME-tls.json" <<JSON
{
  "ca_file": "ca.pem",
  "cert": "$NAME-cert.pem",
  "key": "$NAME-key.pem",
  "require_encryption": true
}
JSON
    echo "$OUT/$NAME-tls.json"
done
