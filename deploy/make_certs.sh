#!/usr/bin/env bash
# Make the certificates of a three-machine handover deployment (deploy/README, DESIGN "Safety
# invariants" 4): one certificate authority and one certificate per identity, whose common name
# (CN) is what the routers' access control matches on (deploy/zenoh/*.json5).
#
#   deploy/make_certs.sh DIR [--san IDENTITY=SAN[,SAN...]]... [--days N] [--force]
#
# Writes DIR/ca.pem, DIR/ca.key and DIR/<identity>.pem + DIR/<identity>.key for every identity.
# An existing CA in DIR is reused (so adding or renewing one identity keeps the others valid);
# an existing identity certificate is kept unless --force. Private keys are mode 0600 and must
# never be committed (deploy/.gitignore); copy to each machine only the keys of the identities
# that run there, and keep ca.key off the machines altogether.
#
# Router certificates carry the names the other routers and the local clients dial them by:
# DNS:router-<machine>, DNS:handover-<machine>, DNS:localhost and IP:127.0.0.1. A site that dials
# a router by another name or address adds it: --san router-planning=IP:192.168.10.2,DNS:plan.lab
set -euo pipefail

IDENTITIES=(router-camera router-planning router-realtime perception grasping planner control
            robot-driver sim operator recorder)

usage() { sed -n '2,18p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }

[[ $# -ge 1 ]] || usage 2
case "$1" in -h|--help) usage 0 ;; esac
OUT="$1"; shift
DAYS=825
FORCE=0
declare -A EXTRA_SAN=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --san)
      [[ $# -ge 2 && "$2" == *=* ]] || { echo "make_certs: --san needs IDENTITY=SAN[,SAN...], e.g. router-planning=IP:10.0.0.2" >&2; exit 2; }
      id="${2%%=*}"; EXTRA_SAN[$id]="${EXTRA_SAN[$id]:+${EXTRA_SAN[$id]},}${2#*=}"; shift 2 ;;
    --days) DAYS="$2"; shift 2 ;;
    --force) FORCE=1; shift ;;
    -h|--help) usage 0 ;;
    *) echo "make_certs: unknown argument '$1' (see --help)" >&2; exit 2 ;;
  esac
done
for id in "${!EXTRA_SAN[@]}"; do
  [[ " ${IDENTITIES[*]} " == *" $id "* ]] || { echo "make_certs: --san for unknown identity '$id'; known: ${IDENTITIES[*]}" >&2; exit 2; }
done
command -v openssl >/dev/null || { echo "make_certs: openssl not found; install it (apt install openssl)" >&2; exit 1; }

mkdir -p "$OUT"
umask 077
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

if [[ ! -s "$OUT/ca.pem" || ! -s "$OUT/ca.key" ]]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$OUT/ca.key" 2>/dev/null
  openssl req -x509 -new -key "$OUT/ca.key" -sha256 -days 3650 -subj "/O=handover/CN=handover-ca" \
    -addext "basicConstraints=critical,CA:TRUE,pathlen:0" \
    -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -addext "subjectKeyIdentifier=hash" \
    -out "$OUT/ca.pem"
  FORCE=1  # a new CA invalidates every certificate signed by an old one
fi

for id in "${IDENTITIES[@]}"; do
  if [[ $FORCE -eq 0 && -s "$OUT/$id.pem" && -s "$OUT/$id.key" ]]; then
    continue
  fi
  san="DNS:$id"
  if [[ "$id" == router-* ]]; then
    machine="${id#router-}"
    san="$san,DNS:handover-$machine,DNS:localhost,IP:127.0.0.1"
  fi
  [[ -n "${EXTRA_SAN[$id]:-}" ]] && san="$san,${EXTRA_SAN[$id]}"
  cat > "$tmp/$id.ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$san
subjectKeyIdentifier=hash
authorityKeyIdentifier=keyid
EXT
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$OUT/$id.key" 2>/dev/null
  openssl req -new -key "$OUT/$id.key" -subj "/O=handover/CN=$id" -out "$tmp/$id.csr"
  openssl x509 -req -in "$tmp/$id.csr" -CA "$OUT/ca.pem" -CAkey "$OUT/ca.key" -CAcreateserial \
    -CAserial "$tmp/ca.srl" -sha256 -days "$DAYS" -extfile "$tmp/$id.ext" -out "$OUT/$id.pem" 2>/dev/null
  chmod 600 "$OUT/$id.key"
  chmod 644 "$OUT/$id.pem"
done
chmod 644 "$OUT/ca.pem"
echo "make_certs: CA and ${#IDENTITIES[@]} identities in $OUT (keep ca.key offline; never commit *.key)"
