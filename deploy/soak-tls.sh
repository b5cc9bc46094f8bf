#!/usr/bin/env bash
# The soak (`htnlift bench soak`) with the stack secured as docs/security.md says, on this host:
# certificates from `htnlift certs`, gRPC mutual TLS for every server and client, the bus over
# mutual TLS with the router's generated access control, and the authorisation policy on. The
# stack runs as the host `stack`; the soak calls RunEpisode as `operator`, the one name
# auth.run_episode lists. Writes docs/soak.md (the report says how it was secured).
#
#   deploy/soak-tls.sh [EPISODES]        (default 500; PYTHON, ALFRED_ROOT and DATA as below)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
EPISODES=${1:-500}
ALFRED_ROOT=${ALFRED_ROOT:-../shared/alfred}
DATA=${DATA:-$ALFRED_ROOT/json_2.1.0/valid_seen}
[[ $EPISODES =~ ^[0-9]+$ ]] || { echo "EPISODES must be a number, not $EPISODES" >&2; exit 2; }
[[ -d $DATA ]] || { echo "no trajectories at $DATA (set DATA or ALFRED_ROOT)" >&2; exit 2; }

work=$(mktemp -d)
htnlift() { "$PY" -m htnlift.cli "$@"; }
cleanup() {
  htnlift --config "$work/stack.yaml" down >/dev/null 2>&1 || true
  rm -rf "$work"
}
trap cleanup EXIT

# this checkout's caches (the trained parser) and, by default, its learned domains: nothing retrains
cache=$("$PY" -c 'from htnlift.common.config import load_config; print(load_config(None).cache_path)')
htnlift certs "$work/certs" --hosts stack=localhost --robots robot0 >/dev/null

write_config() {  # NAME: the certificate this process presents
  cat >"$work/$1.yaml" <<EOF
run_dir: $work/run
cache_dir: $cache
alfred_root: $ALFRED_ROOT
tls: {enabled: true, ca_file: $work/certs/ca.pem, cert_file: $work/certs/$1.pem, key_file: $work/certs/$1.key}
router: {listen: ["tls/127.0.0.1:7447"]}
bus:
  mode: client
  connect: ["tls/localhost:7447"]
  tls_ca_file: $work/certs/ca.pem
  tls_cert_file: $work/certs/$1.pem
  tls_key_file: $work/certs/$1.key
  tls_mutual: true
fleet: {hosts: [stack], robots: [robot0]}
auth: {learn: [operator], reset: [operator], run_episode: [operator], announce: [stack]}
EOF
}
write_config stack
write_config operator

htnlift --config "$work/stack.yaml" up
htnlift --config "$work/operator.yaml" bench soak --data "$DATA" --episodes "$EPISODES"
