#!/usr/bin/env bash
# Two hosts on one machine, as docs/robot.md describes them: network namespaces joined by veth
# pairs on a bridge (the LAN), addressed in the benchmarking range 198.18.0.0/15 only.
#
#   <prefix>stack     198.18.0.1 (stack.lan), and 198.18.0.11 where the delay proxy listens
#   <prefix>robot     198.18.0.2 (robot.lan): the robot's controller, nothing else
#   <prefix>stranger  198.18.0.3: holds the CA's certificate and no certificate of its own
#   <prefix>lan       the bridge
#
#   deploy/two-host.sh up DIR        make the namespaces, hosts files, certificates and configs in DIR
#   deploy/two-host.sh down DIR      kill every process in the namespaces, delete them (idempotent)
#   deploy/two-host.sh stack DIR     start the stack on <prefix>stack (htnlift up; logs in DIR)
#   deploy/two-host.sh robot DIR     start the robot's controller on <prefix>robot (background)
#   deploy/two-host.sh stop HOST     stop every process on a host (the robot's controller, a proxy)
#   deploy/two-host.sh exec HOST CMD...   run CMD on a host (stack, robot, stranger)
#   deploy/two-host.sh link HOST up|down  the host's side of its link
#   deploy/two-host.sh via HOST ADDR      point stack.lan at ADDR in HOST's hosts file
#
# TWO_HOST_PREFIX (default htnlift-) names the namespaces; PYTHON the interpreter (default
# .venv/bin/python); ALFRED_ROOT the data. Root only (ip netns).
set -euo pipefail
cd "$(dirname "$0")/.."
PREFIX=${TWO_HOST_PREFIX:-htnlift-}
PY=${PYTHON:-$PWD/.venv/bin/python}
ALFRED_ROOT=$(realpath "${ALFRED_ROOT:-../shared/alfred}")
HOSTS=(stack robot stranger)
declare -A ADDR=([stack]=198.18.0.1 [robot]=198.18.0.2 [stranger]=198.18.0.3)
PROXY_ADDR=198.18.0.11
ROBOT=kitchen1

die() { echo "two-host: $*" >&2; exit 2; }
[[ $PREFIX =~ ^[a-z0-9-]{1,12}$ ]] || die "TWO_HOST_PREFIX must be 1-12 of a-z, 0-9, -"
ns() { echo "${PREFIX}$1"; }
in_ns() { local host=$1; shift; ip netns exec "$(ns "$host")" "$@"; }

hosts_file() {  # HOST STACK_ADDR: what the host resolves the lab's names to
  mkdir -p "/etc/netns/$(ns "$1")"
  printf '127.0.0.1 localhost\n%s stack.lan\n%s robot.lan\n' "$2" "${ADDR[robot]}" >"/etc/netns/$(ns "$1")/hosts"
}

write_configs() {  # DIR
  local dir=$1 cache
  cache=$("$PY" -c 'from htnlift.common.config import load_config; print(load_config(None).cache_path)')
  domains=$("$PY" -c 'from htnlift.common.config import load_config; c = load_config(None); print(c.resolve(c.planner.domains))')
  # the stack host: the router and the three services the robot calls, on its veth address only
  cat >"$dir/stack.yaml" <<EOF
run_dir: $dir/stack-run
cache_dir: $cache
alfred_root: $ALFRED_ROOT
tls: {enabled: true, ca_file: $dir/certs/ca.pem, cert_file: $dir/certs/stack.pem, key_file: $dir/certs/stack.key}
router: {listen: ["tls/${ADDR[stack]}:7447"]}
bus:
  mode: client
  connect: ["tls/stack.lan:7447"]
  tls_ca_file: $dir/certs/ca.pem
  tls_cert_file: $dir/certs/stack.pem
  tls_key_file: $dir/certs/stack.key
  tls_mutual: true
fleet: {hosts: [stack], robots: [$ROBOT]}
auth: {learn: [operator], reset: [operator], run_episode: [operator], announce: [stack]}
supervisor: {services: [llm, vision, planner]}
llm: {host: ${ADDR[stack]}}
vision: {host: ${ADDR[stack]}}
planner: {host: ${ADDR[stack]}, domains: $domains}
EOF
  # the robot host: its environment only, as a robot's process manager would set it
  cat >"$dir/robot.env" <<EOF
HTNLIFT_ROBOT=$ROBOT
HTNLIFT_RUN_DIR=$dir/robot-run
HTNLIFT_CACHE_DIR=$cache
HTNLIFT_ALFRED_ROOT=$ALFRED_ROOT
HTNLIFT_TLS__ENABLED=true
HTNLIFT_TLS__CA_FILE=$dir/certs/ca.pem
HTNLIFT_TLS__CERT_FILE=$dir/certs/$ROBOT.pem
HTNLIFT_TLS__KEY_FILE=$dir/certs/$ROBOT.key
HTNLIFT_BUS__MODE=client
HTNLIFT_BUS__CONNECT=tls/stack.lan:7447
HTNLIFT_BUS__TLS_CA_FILE=$dir/certs/ca.pem
HTNLIFT_BUS__TLS_CERT_FILE=$dir/certs/$ROBOT.pem
HTNLIFT_BUS__TLS_KEY_FILE=$dir/certs/$ROBOT.key
HTNLIFT_BUS__TLS_MUTUAL=true
HTNLIFT_LLM__ADDRESS=stack.lan:50051
HTNLIFT_VISION__ADDRESS=stack.lan:50052
HTNLIFT_PLANNER__ADDRESS=stack.lan:50053
HTNLIFT_CALL_KEEPALIVE_S=4
EOF
  # the operator, on the robot host: it calls the controller on the robot's loopback
  cat >"$dir/operator.env" <<EOF
HTNLIFT_RUN_DIR=$dir/operator-run
HTNLIFT_CACHE_DIR=$cache
HTNLIFT_ALFRED_ROOT=$ALFRED_ROOT
HTNLIFT_TLS__ENABLED=true
HTNLIFT_TLS__CA_FILE=$dir/certs/ca.pem
HTNLIFT_TLS__CERT_FILE=$dir/certs/operator.pem
HTNLIFT_TLS__KEY_FILE=$dir/certs/operator.key
HTNLIFT_CONTROLLER__ADDRESS=127.0.0.1:50054
EOF
}

up() {
  local dir=$1
  mkdir -p "$dir"
  down "$dir" 2>/dev/null || true
  ip netns add "$(ns lan)"
  in_ns lan ip link add br0 type bridge
  in_ns lan ip link set br0 up
  for host in "${HOSTS[@]}"; do
    ip netns add "$(ns "$host")"
    ip link add name eth0 netns "$(ns "$host")" type veth peer name "p-$host" netns "$(ns lan)"
    in_ns lan ip link set "p-$host" master br0 up
    in_ns "$host" ip addr add "${ADDR[$host]}/24" dev eth0
    in_ns "$host" ip link set eth0 up
    in_ns "$host" ip link set lo up
    hosts_file "$host" "${ADDR[stack]}"
  done
  in_ns stack ip addr add "$PROXY_ADDR/24" dev eth0
  "$PY" -m htnlift.cli certs "$dir/certs" --hosts "stack=stack.lan,${ADDR[stack]},$PROXY_ADDR" \
    --robots "$ROBOT=robot.lan,${ADDR[robot]}" >/dev/null
  mkdir -p "$dir/stranger-certs" && cp "$dir/certs/ca.pem" "$dir/stranger-certs/"
  write_configs "$dir"
  echo "two-host: up in $dir (namespaces $(ns stack), $(ns robot), $(ns stranger), $(ns lan))"
}

stop_host() {  # NAMESPACE: TERM every process in it, KILL what is left after 10 s
  local name=$1 sig pids
  for sig in TERM KILL; do
    pids=$(ip netns pids "$name" 2>/dev/null || true)
    [[ -z $pids ]] && return 0
    kill -s "$sig" $pids 2>/dev/null || true
    for _ in $(seq 50); do [[ -z $(ip netns pids "$name" 2>/dev/null || true) ]] && return 0; sleep 0.2; done
  done
}

down() {
  local host name
  for host in "${HOSTS[@]}" lan; do
    name=$(ns "$host")
    ip netns list | grep -qw "^$name" || continue
    stop_host "$name"
    ip netns del "$name"
    rm -rf "/etc/netns/$name"
  done
}

cmd=${1:-}; shift || true
case $cmd in
  up) [[ $# -eq 1 ]] || die "up DIR"; up "$(realpath -m "$1")" ;;
  down) [[ $# -eq 1 ]] || die "down DIR"; down "$1" ;;
  stack)
    [[ $# -eq 1 ]] || die "stack DIR"
    in_ns stack "$PY" -m htnlift.cli --config "$1/stack.yaml" up ;;
  robot)
    [[ $# -eq 1 ]] || die "robot DIR"
    # setsid: the controller outlives this script; `down` kills it with the namespace's processes
    (set -a; . "$1/robot.env"; set +a; exec ip netns exec "$(ns robot)" setsid "$PY" -m htnlift.cli serve controller \
      >>"$1/robot-controller.log" 2>&1 </dev/null) &
    echo "two-host: controller of $ROBOT starting on $(ns robot) (log $1/robot-controller.log)" ;;
  stop)
    [[ $# -eq 1 && -n ${ADDR[${1:-}]:-} ]] || die "stop HOST"
    stop_host "$(ns "$1")" ;;
  exec)
    [[ $# -ge 2 ]] || die "exec HOST CMD..."
    host=$1; shift; [[ -n ${ADDR[$host]:-} ]] || die "no host $host"
    exec ip netns exec "$(ns "$host")" "$@" ;;  # exec: the caller's pid is the command's, to signal
  link)
    [[ $# -eq 2 && ($2 == up || $2 == down) ]] || die "link HOST up|down"
    in_ns "$1" ip link set eth0 "$2" ;;
  via)
    [[ $# -eq 2 ]] || die "via HOST ADDR"
    hosts_file "$1" "$2" ;;
  *) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; [[ $cmd == -h || $cmd == --help ]] || exit 2 ;;
esac
