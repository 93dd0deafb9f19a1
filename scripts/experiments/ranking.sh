#!/usr/bin/env bash
# Issue 9: the planner's view of one model (metaworld.ranking): MODEL served on 127.0.0.1:$PORT,
# the first-round candidate sets of evaluate's trials (G = 32 uniform proposals, test1-test3,
# seeds 0-1, TRIALS per seed) rolled out and scored; top-1 success (the closed loop of those
# trials), floor and AUC within the sets, by reward and by success probability; one contact
# sheet per task. Resumable (sets.jsonl).
# usage: scripts/experiments/ranking.sh NAME MODEL_DIR   → runs/ranking/NAME/
# The cups' view (G = 300 smooth proposals): TASKS="push_cup_away push_cup_left_to_right"
# TRIALS=2 ARGS="--candidates 300 --proposal smooth" (…/ranking.sh NAME-cups MODEL_DIR).
set -euo pipefail
cd "$(dirname "$0")/../.."
name=$1; model=$2
PY=${PY:-.venv/bin/python}
BIN=${BIN:-./target/release}
PORT=${PORT:-50193}
TRIALS=${TRIALS:-4}
TASKS=${TASKS:-close_drawer move_faucet_handle}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p runs/ranking
A2R_METRICS_ADDR=off "$BIN/a2r-server" --addr "127.0.0.1:$PORT" --model-dir "$model" \
  > "runs/ranking/$name.server.log" 2>&1 &
pid=$!
trap 'kill $pid; wait $pid || true' EXIT
# shellcheck disable=SC2086
"$PY" -m adapt2reward_sim.metaworld.ranking --addr "127.0.0.1:$PORT" --tasks $TASKS \
  --trials "$TRIALS" --sheet 1 ${ARGS:-} --out "runs/ranking/$name" 2>&1 | tail -n 3
