#!/usr/bin/env bash
# The compose evaluation stack end to end on this machine (run by scripts/test.sh): builds the
# images, brings the server and Prometheus up, checks from outside the stack (grpcurl: health,
# reflection, GetModelInfo), runs the evaluation job and checks its results directory, checks
# the server's metrics and Prometheus' scrape counted the job's calls, stops the server
# (drained: exit 0) and tears the stack down. Its own project name, ports and results dir.
set -euo pipefail
cd "$(dirname "$0")/.."
fail() { echo "test-stack: FAIL: $*" >&2; exit 1; }
GRPCURL=${GRPCURL:-.venv/bin/grpcurl}
[ -x "$GRPCURL" ] || GRPCURL=$(command -v grpcurl) || fail "grpcurl not found"
export COMPOSE_PROJECT_NAME=a2r-stack-test
export A2R_PORT=${A2R_PORT:-50171} A2R_METRICS_PORT=${A2R_METRICS_PORT:-9474}
export A2R_PROMETHEUS_PORT=${A2R_PROMETHEUS_PORT:-9190}
export A2R_UID=$(id -u) A2R_GID=$(id -g)
export TASKS=close_drawer VARIANTS=test1 SEEDS=0 TRIALS=2 CANDIDATES=8
RESULTS_DIR=$(mktemp -d)
export RESULTS_DIR
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
c=("${compose[@]}" --profile metrics)
cleanup() { "${c[@]}" down --timeout 40 >/dev/null 2>&1 || true; rm -rf "$RESULTS_DIR"; }
trap cleanup EXIT
s=$SECONDS
[ -n "${SKIP_BUILD:-}" ] || IMAGES="server sim prometheus" docker/build.sh
echo "test-stack: images ready ($((SECONDS - s)) s)"
"${c[@]}" up -d server prometheus
server=$("${c[@]}" ps -q server)
for _ in $(seq 90); do
  [ "$(docker inspect --format '{{.State.Health.Status}}' "$server")" = healthy ] && break
  sleep 2
done
[ "$(docker inspect --format '{{.State.Health.Status}}' "$server")" = healthy ] \
  || fail "server not healthy: $(docker logs --tail 5 "$server" 2>&1)"
addr=127.0.0.1:$A2R_PORT
# (Outputs captured before grep: grep -q closing the pipe early would fail it under pipefail.)
services=$("$GRPCURL" -plaintext "$addr" list)
grep -qx adapt2reward.v1.RewardService <<<"$services" \
  || fail "reflection does not list the reward service: $services"
health=$("$GRPCURL" -plaintext -d '{"service": "adapt2reward.v1.RewardService"}' "$addr" \
  grpc.health.v1.Health/Check)
grep -q '"SERVING"' <<<"$health" || fail "health is not SERVING: $health"
info=$("$GRPCURL" -plaintext "$addr" adapt2reward.v1.RewardService/GetModelInfo)
model=$(sed -n 's/.*"modelId": "\(.*\)".*/\1/p' <<<"$info")
[ -n "$model" ] || fail "GetModelInfo gave no model id"
echo "test-stack: server healthy, serving $model ($((SECONDS - s)) s)"

"${c[@]}" run --rm eval || fail "the evaluation job failed"
for row in vmpc-server vmpc-random; do
  for f in success.md success.csv success.png trials.jsonl; do
    [ -s "$RESULTS_DIR/$row/$f" ] || fail "no $row/$f in the results"
  done
  n=$(wc -l < "$RESULTS_DIR/$row/trials.jsonl")
  [ "$n" -eq "$TRIALS" ] || fail "$row: $n trials, expected $TRIALS"
done
grep -q "$model" "$RESULTS_DIR/vmpc-server/trials.jsonl" || fail "trials do not record $model"
echo "test-stack: evaluation job wrote its tables ($((SECONDS - s)) s)"

metrics=$(curl -sf "127.0.0.1:$A2R_METRICS_PORT/metrics") || fail "no metrics"
scored=$(sed -n 's/^a2r_trajectories_scored_total \([0-9.e+]*\)$/\1/p' <<<"$metrics")
[ -n "$scored" ] && awk -v n="$scored" -v g="$CANDIDATES" 'BEGIN { exit !(n >= g) }' \
  || fail "metrics counted $scored trajectories, fewer than one planning step's $CANDIDATES"
for _ in $(seq 20); do
  got=$(curl -sf "127.0.0.1:$A2R_PROMETHEUS_PORT/api/v1/query?query=a2r_trajectories_scored_total" || true)
  grep -q '"value":\[[0-9.]*,"[1-9]' <<<"$got" && break
  sleep 2
done
grep -q '"value":\[[0-9.]*,"[1-9]' <<<"$got" || fail "Prometheus has not scraped the server: $got"
echo "test-stack: metrics and Prometheus counted $scored trajectories"

"${c[@]}" stop --timeout 40 server >/dev/null
code=$(docker inspect --format '{{.State.ExitCode}}' "$server")
[ "$code" = 0 ] || fail "server exited $code on SIGTERM"
echo "test-stack: ok in $((SECONDS - s)) s"
