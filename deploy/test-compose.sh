#!/usr/bin/env bash
# Prove the containerized stack (host networking, everything on 127.0.0.1). Brings it up from
# the images `make images` built, with fresh volumes, and takes it down (volumes removed) at the
# end, whatever happens. Each step prints what it measured; any failure exits non-zero.
#   1. router, five services and Prometheus come up; the six health checks pass (time to healthy)
#   2. `htnlift learn --through-stack --announce` in the learner container: the planner container
#      answers with the new version without a restart
#   3. N valid_seen episodes (default 5) through the containerized controller, the robot side
#      knowing only the router endpoint and the services' addresses, give the same outcomes
#      (success, failing stage) as the same episodes in-process on the host with the same
#      domains; differences in steps or plans are counted and reported
#   4. the planner container killed (SIGKILL of its process, as a crash or the OOM killer would):
#      the engine restarts it (restart policy), it is healthy again, and the next episodes succeed
#      as before. (`docker kill` itself is an explicit stop to the engine, which no restart policy
#      undoes: measured on Docker 20.10 for always, unless-stopped and on-failure; the script
#      checks that too, then brings it back with compose up.)
#   5. Prometheus (in its container) has scraped the planner's search times
#   6. the planner container switched to PANDA (PLANNER_BACKEND=panda, the binaries built into its
#      image): a user's HDDL (an IPC 2020 problem) planned through PlanHDDL from the host, the same
#      episodes through the containers ending as they did with the in-process search, and
#      Prometheus holding the searches with backend="panda"
# Environment: ALFRED_DATA (default ../shared/alfred), EPISODES (5), PYTHON (.venv/bin/python),
#   IPC_PROBLEM: the user's HDDL of step 6 (default ../shared/ipc2020/total-order/Transport/pfile01.hddl,
#   its domain.hddl beside it),
#   REPORT: write what was measured to this Markdown file (make test-compose: docs/deploy.md),
#   SEED_CACHE: a cache directory (the trained parser, converted models, priors) copied into the
#   fresh state volume (default .htnlift/cache when it holds a trained parser; SEED_CACHE=none
#   trains the parser in the llm container on the first parse: about 2 minutes on two cores,
#   during which the episodes wait).
set -euo pipefail
cd "$(dirname "$0")/.."
say() { echo "test-compose: $*" >&2; }
fail() { say "FAILED: $*"; exit 1; }
version=$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml | head -1)
python=${PYTHON:-.venv/bin/python}
htnlift=$(dirname "$python")/htnlift
episodes=${EPISODES:-5}
export ALFRED_DATA=$(cd "${ALFRED_DATA:-../shared/alfred}" && pwd)
# the learner's own first-start learning is off here: step 2 proves a version the test asks for
export LEARN_ON_EMPTY_STORE=false  # (a compose variable: HTNLIFT_* would be read as htnlift config)
project=htnlift-test
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
compose+=(-p "$project" -f deploy/compose.host.yaml)
services=(router llm vision planner controller learner)

docker info >/dev/null 2>&1 || fail "no Docker engine answers (start one: dockerd --bridge=none --iptables=false --ip-masq=false)"
for t in "${services[@]}" prometheus; do
  docker image inspect "htnlift/$t:$version" >/dev/null 2>&1 || fail "image htnlift/$t:$version is missing: run make images"
done

work=$(mktemp -d /var/tmp/htnlift-test-compose.XXXXXX)
cleanup() {
  code=$?
  if [ $code -ne 0 ]; then
    "${compose[@]}" ps >&2 || true
    for s in "${services[@]}"; do "${compose[@]}" logs --no-color --tail 15 "$s" >&2 2>/dev/null || true; done
  fi
  "${compose[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
  rm -rf "$work"
  if [ -n "${restart_user_stack:-}" ]; then "${user_stack[@]}" up -d >/dev/null 2>&1 || say "could not restart the htnlift stack"; fi
  exit $code
}
trap cleanup EXIT
id_of() { "${compose[@]}" ps -q "$1"; }
health_of() { docker inspect --format '{{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}' "$(id_of "$1")" 2>/dev/null || echo gone; }
wait_healthy() {  # wait_healthy SECONDS SERVICE...
  local limit=$1; shift
  local deadline=$(($(date +%s) + limit))
  for s in "$@"; do
    until [ "$(health_of "$s")" = healthy ]; do
      [ "$(date +%s)" -lt "$deadline" ] || fail "$s not healthy within ${limit} s (it is $(health_of "$s"))"
      sleep 2
    done
  done
}

prometheus_count() {  # prometheus_count QUERY: its value once above 0 (within 60 s), else fails
  local deadline=$(($(date +%s) + 60)) n
  until n=$("$python" - "$1" <<'EOF'
import json, sys, urllib.parse, urllib.request
url = "http://127.0.0.1:9090/api/v1/query?query=" + urllib.parse.quote(sys.argv[1])
r = json.load(urllib.request.urlopen(url, timeout=5))["data"]["result"]
print(int(float(r[0]["value"][1])) if r else 0)
EOF
) && [ "${n:-0}" -gt 0 ]; do
    [ "$(date +%s)" -lt "$deadline" ] || return 1
    sleep 2
  done
  echo "$n"
}

# a stack started by `make compose-up` holds the same host ports: stopped here (its volumes
# kept) and started again at the end
if [ "${compose[0]}" = docker ]; then user_stack=(docker compose); else user_stack=(docker-compose); fi
user_stack+=(-p htnlift -f deploy/compose.host.yaml)
if [ -n "$("${user_stack[@]}" ps -q 2>/dev/null)" ]; then
  say "stopping the running compose stack (project htnlift; volumes kept) for the test; it is started again after"
  "${user_stack[@]}" down >/dev/null 2>&1
  restart_user_stack=1
fi
for port in 7447 50051 50052 50053 50054 50055 9101 9102 9103 9104 9105 9090; do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then fail "127.0.0.1:$port is in use (a stack from make up? make down first)"; fi
done
"${compose[@]}" down -v --remove-orphans >/dev/null 2>&1 || true
seed=${SEED_CACHE:-.htnlift/cache}
if [ "$seed" != none ] && ! compgen -G "$seed/parser-*/model.json" >/dev/null; then
  # the in-process comparison needs it too: trained once, on the host, then copied in
  say "no trained parser in $seed: training it in-process first (about 2 minutes on two cores, once)"
  "$htnlift" parse "Put a washed apple in the fridge." >/dev/null || fail "training the parser"
fi
if [ "$seed" != none ] && compgen -G "$seed/parser-*/model.json" >/dev/null; then
  say "seeding the state volume's cache from $seed (the trained parser, converted models, priors)"
  docker volume create "${project}_htnlift-state" >/dev/null
  docker run --rm --network none -v "${project}_htnlift-state:/var/lib/htnlift" -v "$(cd "$seed" && pwd):/seed:ro" \
    --user 0:0 --entrypoint sh "htnlift/planner:$version" \
    -c 'mkdir -p /var/lib/htnlift/cache && cp -r /seed/. /var/lib/htnlift/cache/ && chown -R 10001:10001 /var/lib/htnlift'  # as the files' owner, then handed to the services' user
fi

say "1. compose up"
start=$(date +%s)
"${compose[@]}" up -d >/dev/null 2>&1 || { "${compose[@]}" up -d; fail "compose up"; }
wait_healthy 600 "${services[@]}"
healthy_s=$(($(date +%s) - start))
say "   all six healthy through their container health checks in ${healthy_s} s"
for s in "${services[@]}"; do
  user=$(docker inspect --format '{{.Config.User}}' "$(id_of "$s")")
  [ "$user" = 10001:10001 ] || fail "$s runs as '$user', not the image's non-root user"
done
say "   every container runs as uid 10001"

say "2. learn in the learner container; the planner loads the new version without a restart"
planner_started=$(docker inspect --format '{{.State.StartedAt}}' "$(id_of planner)")
before=$(docker exec "$(id_of planner)" htnlift domains --through-stack 2>/dev/null | "$python" -c 'import json,sys; print(json.load(sys.stdin)["version"])' || true)
docker exec "$(id_of learner)" htnlift learn --through-stack --announce --data /data/alfred/json_2.1.0/train \
  --json /var/lib/htnlift/learn.json >/dev/null 2>"$work/learn.err" || { tail -5 "$work/learn.err" >&2; fail "learn in the learner container"; }
learned=$(docker exec "$(id_of learner)" htnlift domains | "$python" -c 'import json,sys; print(json.load(sys.stdin)["version"])')
deadline=$(($(date +%s) + 60))
until [ "$(docker exec "$(id_of planner)" htnlift domains --through-stack 2>/dev/null | "$python" -c 'import json,sys; print(json.load(sys.stdin)["version"])' 2>/dev/null)" = "$learned" ]; do
  [ "$(date +%s)" -lt "$deadline" ] || fail "the planner did not load version $learned within 60 s"
  sleep 1
done
[ "$(docker inspect --format '{{.State.StartedAt}}' "$(id_of planner)")" = "$planner_started" ] || fail "the planner was restarted"
say "   the planner went from '${before:-none}' to '$learned' without a restart"

say "3. $episodes valid_seen episodes through the containerized controller, and in-process"
docker cp "$(id_of learner):/var/lib/htnlift/domains/versions/$learned" "$work/$learned"
docker exec "$(id_of controller)" htnlift eval --through-stack --data /data/alfred/json_2.1.0/valid_seen \
  --limit "$episodes" --json /var/lib/htnlift/compose-eval.json >/dev/null 2>"$work/eval.err" \
  || { tail -5 "$work/eval.err" >&2; fail "eval through the containers"; }
docker cp "$(id_of controller):/var/lib/htnlift/compose-eval.json" "$work/containers.json"
"$htnlift" eval --data "$ALFRED_DATA/json_2.1.0/valid_seen" --limit "$episodes" --domains "$work/$learned" \
  --json "$work/inprocess.json" >/dev/null 2>"$work/inprocess.err" || { tail -5 "$work/inprocess.err" >&2; fail "eval in-process"; }
"$python" - "$work/containers.json" "$work/inprocess.json" 2>"$work/compare.txt" <<'EOF' || { cat "$work/compare.txt" >&2; fail "the containers' episodes differ from in-process"; }
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
# The outcome (success and the failing stage) must agree; steps and plans are reported: an
# episode is not yet a deterministic function of its inputs (issue 18 item 8).
ea, eb = a["episodes_detail"], b["episodes_detail"]
assert [e["episode"] for e in ea] == [e["episode"] for e in eb], "not the same episodes"
outcome = [(x["episode"], k, x[k], y[k]) for x, y in zip(ea, eb) for k in ("success", "failure_stage") if x[k] != y[k]]
detail = [x["episode"] for x, y in zip(ea, eb) if (x["steps"], x["plan"]) != (y["steps"], y["plan"])]
for d in outcome:
    print("test-compose:    outcome differs:", *d, file=sys.stderr)
print(f"test-compose:    {sum(e['success'] for e in ea)}/{len(ea)} succeeded in the containers, "
      f"{sum(e['success'] for e in eb)}/{len(eb)} in-process; outcomes differ in {len(outcome)}; "
      f"steps or plan differ in {len(detail)} of {len(ea)}", file=sys.stderr)
sys.exit(1 if outcome else 0)
EOF
cat "$work/compare.txt" >&2

say "4. the planner container killed"
planner_id=$(id_of planner)
docker kill "$planner_id" >/dev/null
sleep 5
[ "$(docker inspect --format '{{.State.Running}}' "$planner_id")" = false ] \
  || fail "docker kill: the engine restarted the planner (expected: an explicit stop, never restarted)"
say "   docker kill: stopped, and (as the engine treats an explicit stop) not restarted; compose up brings it back"
"${compose[@]}" up -d planner >/dev/null 2>&1
wait_healthy 180 planner
planner_id=$(id_of planner)
restarts=$(docker inspect --format '{{.RestartCount}}' "$planner_id")
kill -KILL "$(docker inspect --format '{{.State.Pid}}' "$planner_id")"   # a crash: the restart policy's case
killed=$(date +%s)
deadline=$((killed + 120))
until [ "$(docker inspect --format '{{.RestartCount}}' "$planner_id")" -gt "$restarts" ] \
  && [ "$(docker inspect --format '{{.State.Running}}' "$planner_id")" = true ]; do
  [ "$(date +%s)" -lt "$deadline" ] || fail "the crashed planner container was not restarted within 120 s"
  sleep 1
done
wait_healthy 180 planner
recovered_s=$(($(date +%s) - killed))
say "   SIGKILL of its process: restarted by the engine (restart policy) and healthy ${recovered_s} s after"
docker exec "$(id_of controller)" htnlift eval --through-stack --data /data/alfred/json_2.1.0/valid_seen \
  --limit "$episodes" --json /var/lib/htnlift/after-kill.json >/dev/null 2>"$work/after.err" \
  || { tail -5 "$work/after.err" >&2; fail "eval after the kill"; }
docker cp "$(id_of controller):/var/lib/htnlift/after-kill.json" "$work/after.json"
"$python" - "$work/containers.json" "$work/after.json" 2>"$work/after.txt" <<'EOF' || { cat "$work/after.txt" >&2; fail "the episodes after the restart differ"; }
import json, sys
a, b = (json.load(open(p))["episodes_detail"] for p in sys.argv[1:3])
same = [(x["success"], x["failure_stage"]) == (y["success"], y["failure_stage"]) for x, y in zip(a, b)]
print(f"test-compose:    after the restart {sum(e['success'] for e in b)}/{len(b)} succeeded, "
      f"{sum(same)}/{len(b)} with the same outcome as before", file=sys.stderr)
sys.exit(0 if all(same) else 1)
EOF
cat "$work/after.txt" >&2

say "5. Prometheus scraped the planner's search times"
n=$(prometheus_count 'sum(htnlift_planner_search_seconds_count)') \
  || fail "Prometheus has no htnlift_planner_search_seconds samples"
say "   $n searches in htnlift_planner_search_seconds (since the planner's restart)"

say "6. the planner container with PANDA (PLANNER_BACKEND=panda)"
problem=${IPC_PROBLEM:-../shared/ipc2020/total-order/Transport/pfile01.hddl}
[ -f "$problem" ] && [ -f "$(dirname "$problem")/domain.hddl" ] || fail "no IPC problem at $problem (set IPC_PROBLEM)"
PLANNER_BACKEND=panda "${compose[@]}" up -d planner >/dev/null 2>&1 || fail "compose up of the planner with PANDA"
wait_healthy 180 planner
backend=$(docker exec "$(id_of planner)" printenv HTNLIFT_PLANNER__BACKEND)
[ "$backend" = panda ] || fail "the planner container's backend is '$backend', not panda"
plan_start=$("$python" -c 'import time; print(time.time())')
"$htnlift" plan --through-stack --timeout 30 "$(dirname "$problem")/domain.hddl" "$problem" >"$work/ipc.plan" 2>"$work/ipc.err" \
  || { tail -5 "$work/ipc.err" >&2; fail "PlanHDDL with PANDA in the container on $problem"; }
plan_s=$("$python" -c "import time; print(f'{time.time() - $plan_start:.2f}')")
actions=$(sed -n '/^==>/,/^root/p' "$work/ipc.plan" | grep -cE '^[0-9]+ ' || true)  # the primitives
grep -q '^==>' "$work/ipc.plan" || fail "PlanHDDL answered no IPC plan for $problem"
ipc_name="$(basename "$(dirname "$problem")") $(basename "$problem" .hddl)"
say "   PlanHDDL on $ipc_name: a plan of $actions actions in the IPC format in ${plan_s} s from the host"
docker exec "$(id_of controller)" htnlift eval --through-stack --data /data/alfred/json_2.1.0/valid_seen \
  --limit "$episodes" --json /var/lib/htnlift/panda-eval.json >/dev/null 2>"$work/panda.err" \
  || { tail -5 "$work/panda.err" >&2; fail "eval through the containers with PANDA"; }
docker cp "$(id_of controller):/var/lib/htnlift/panda-eval.json" "$work/panda.json"
"$python" - "$work/containers.json" "$work/panda.json" 2>"$work/panda.txt" <<'EOF' || { cat "$work/panda.txt" >&2; fail "the episodes with PANDA end otherwise than with the in-process search"; }
import json, sys
a, b = (json.load(open(p))["episodes_detail"] for p in sys.argv[1:3])
assert [e["episode"] for e in a] == [e["episode"] for e in b], "not the same episodes"
same = [(x["success"], x["failure_stage"]) == (y["success"], y["failure_stage"]) for x, y in zip(a, b)]
print(f"test-compose:    with PANDA {sum(e['success'] for e in b)}/{len(b)} succeeded, with the in-process search "
      f"{sum(e['success'] for e in a)}/{len(a)}; {sum(same)}/{len(b)} ended alike", file=sys.stderr)
sys.exit(0 if all(same) else 1)
EOF
cat "$work/panda.txt" >&2
n_panda=$(prometheus_count 'sum(htnlift_planner_search_seconds_count{backend="panda"})') \
  || fail "Prometheus has no htnlift_planner_search_seconds samples with backend=\"panda\""
say "   $n_panda searches in htnlift_planner_search_seconds{backend=\"panda\"}"
sizes=""
for t in "${services[@]}" prometheus; do
  mb=$(($(docker image inspect --format '{{.Size}}' "htnlift/$t:$version") / 1000000))
  torch=-  # whether the image's environment can import torch (Prometheus's has no Python environment)
  [ "$t" = prometheus ] || torch=$(docker run --rm --network none --entrypoint python "htnlift/$t:$version" \
    -c 'import importlib.util as u; print("yes" if u.find_spec("torch") else "no")')
  say "   image htnlift/$t:$version $mb MB (torch: $torch)"
  sizes+="| htnlift/$t:$version | $mb MB | $torch |"$'\n'
done
full_mb=$(($(docker image inspect --format '{{.Size}}' "htnlift/llm:$version") / 1000000))
planner_mb=$(($(docker image inspect --format '{{.Size}}' "htnlift/planner:$version") / 1000000))
vision_mb=$(($(docker image inspect --format '{{.Size}}' "htnlift/vision:$version") / 1000000))
if [ -n "${REPORT:-}" ]; then
  base=$(docker image inspect --format '{{index .Config.Labels "htnlift.base"}}' "htnlift/planner:$version")
  engine=$(docker version --format '{{.Server.Version}}')
  composer=$("${compose[@]:0:${#compose[@]}-4}" version --short 2>/dev/null || echo "?")
  cat >"$REPORT" <<EOF
# The containers, proved

Regenerate with \`make base-image images && make test-compose\` (deploy/test-compose.sh with REPORT=docs/deploy.md: it brings the host-network compose stack up with fresh volumes, proves it, and takes it down).

Measured $(date -u +%Y-%m-%d) on $(uname -m), $(nproc) cores, Docker
engine $engine, compose $composer; base image \`$base\`.

| step | measured |
| --- | --- |
| router, five services and Prometheus up; six container health checks healthy | ${healthy_s} s after \`compose up\` |
| every container's user | uid 10001 (non-root) |
| \`htnlift learn --through-stack --announce\` in the learner container | the planner container went from '${before:-none}' to '$learned', not restarted |
| $episodes valid_seen episodes through the containerized controller | $(sed -n 's/^test-compose: *//p' "$work/compare.txt" | tr '\n' ' ') |
| \`docker kill\` of the planner container | stopped and not restarted (the engine treats it as an explicit stop, whatever the restart policy); \`compose up\` brings it back |
| SIGKILL of the planner container's process (a crash) | restarted by the engine (restart policy), healthy ${recovered_s} s after the kill; $(sed -n 's/^test-compose: *//p' "$work/after.txt" | tr '\n' ' ') |
| Prometheus (its container) | $n planner searches in \`htnlift_planner_search_seconds\` |
| the planner container with PANDA (\`PLANNER_BACKEND=panda\`, binaries built into the image) | \`htnlift plan --through-stack\` on IPC 2020 $ipc_name: a plan of $actions actions in the IPC format in ${plan_s} s from the host; $episodes episodes through the containers: $(sed -n 's/^test-compose: *//p' "$work/panda.txt" | tr '\n' ' ') |
| Prometheus, PANDA's searches | $n_panda in \`htnlift_planner_search_seconds{backend="panda"}\` |

Each service image carries its service's extra (pyproject.toml): the llm's, the controller's and
the learner's every extra (torch among them), the planner's and the vision's their own alone, the
planner's with PANDA's three binaries. Before the extras, every service image carried the full
environment: the size of the llm's image here, ${full_mb} MB.

| image | size | torch |
| --- | ---: | --- |
${sizes}
EOF
  "$python" -m htnlift.evaluation.reports "$REPORT" --area "deploy: the containers" \
    --result "healthy ${healthy_s} s after compose up, a crashed planner back in ${recovered_s} s; PANDA in the planner image; planner ${planner_mb} MB, vision ${vision_mb} MB, no torch" \
    --split "$episodes valid_seen episodes through the containers, in-process search and PANDA"
  say "wrote $REPORT"
fi
say "passed (healthy in ${healthy_s} s)"
