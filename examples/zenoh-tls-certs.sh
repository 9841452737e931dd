#!/usr/bin/env bash
# Certificates for the Zenoh transport over TLS with mutual authentication (docs/protocol.md §10,
# "Over the network"): one certificate authority and, per name, a key and a certificate signed by
# it whose common name (CN) is the name — the name the access-control rules allow (the
# controller's and the plant's, `--zenoh-tls-allow-*`).
#
#   examples/zenoh-tls-certs.sh OUTDIR [--san SAN[,SAN…]] NAME…
#
# OUTDIR/ca.pem (give it to every peer), OUTDIR/ca.key (keep it off the peers), OUTDIR/NAME.pem and
# OUTDIR/NAME.key (mode 0600) for each NAME. The certificates are valid for DNS:localhost,
# IP:127.0.0.1 and every --san entry (e.g. `--san IP:10.0.0.5,DNS:plant.example`): a peer that
# connects to `tls/HOST:PORT` checks that the listener's certificate names HOST. ECDSA P-256, 365
# days. An existing ca.pem/ca.key in OUTDIR is reused, so names can be added later.
# Needs the openssl command-line tool.
set -euo pipefail

usage() { echo "usage: $0 OUTDIR [--san SAN[,SAN...]] NAME..." >&2; exit 2; }
[ $# -ge 2 ] || usage
out=$1; shift
san="DNS:localhost,IP:127.0.0.1"
if [ "${1:-}" = "--san" ]; then
  [ $# -ge 3 ] || usage
  san="$san,$2"; shift 2
fi
[ $# -ge 1 ] || usage
command -v openssl >/dev/null || { echo "$0: the openssl command-line tool is needed" >&2; exit 1; }
mkdir -p "$out"
umask 077

if [ ! -f "$out/ca.pem" ] || [ ! -f "$out/ca.key" ]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca.key" 2>/dev/null
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days 365 -subj "/CN=madrpc-ca" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem" 2>/dev/null
fi

for name in "$@"; do
  case "$name" in
    ''|*/*|*[!A-Za-z0-9._-]*) echo "$0: a name is letters, digits, '.', '_' or '-': '$name'" >&2; exit 2 ;;
  esac
  ext=$(mktemp)
  printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=%s\n' "$san" > "$ext"
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$name.key" 2>/dev/null
  openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$out/$name.csr" 2>/dev/null
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days 365 -sha256 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
  rm -f "$out/$name.csr" "$ext"
  chmod 644 "$out/$name.pem"
done
chmod 644 "$out/ca.pem"
echo "$out"
