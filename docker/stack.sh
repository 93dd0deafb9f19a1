#!/usr/bin/env bash
# One command for the evaluation stack: build the images (docker/build.sh), bring the server up,
# run the MetaWorld evaluation job against it to a results table, tear the stack down; exits
# with the job's status. Job sizes and RESULTS_DIR as in docker-compose.yml, e.g.
#   TASKS=all VARIANTS="test1 test2 test3" SEEDS="0 1 2" TRIALS=10 CANDIDATES=32 docker/stack.sh
# METRICS=1 also starts Prometheus (http://127.0.0.1:9090) and leaves the stack up.
set -euo pipefail
cd "$(dirname "$0")/.."
export RESULTS_DIR=${RESULTS_DIR:-$PWD/results/compose}
export A2R_UID=${A2R_UID:-$(id -u)} A2R_GID=${A2R_GID:-$(id -g)}
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
images="server sim"
[ -n "${METRICS:-}" ] && images="$images prometheus"
[ -n "${SKIP_BUILD:-}" ] || IMAGES=$images docker/build.sh
mkdir -p "$RESULTS_DIR"
s=$SECONDS
profile=(); [ -n "${METRICS:-}" ] && profile=(--profile metrics)
"${compose[@]}" "${profile[@]}" up -d server ${METRICS:+prometheus}
status=0
"${compose[@]}" run --rm eval || status=$?
[ -n "${METRICS:-}" ] || "${compose[@]}" down --timeout 40
echo "stack: job exit $status in $((SECONDS - s)) s; results in $RESULTS_DIR"
for t in "$RESULTS_DIR"/*/success.md; do [ -f "$t" ] && { echo "== $t"; cat "$t"; }; done
exit "$status"
