#!/usr/bin/env bash
# Issue 5 closed-loop evaluation: MetaWorld visual MPC (random shooting, G candidates of 60
# actions, 4 frames each scored, the best executed) on the 4 target tasks, for every trained model
# (each served by its own a2r-server) and the random and oracle rows. Environment-generalisation
# models run in test1-test3, task-generalisation models in train; random/oracle in all four.
# Resumable and incremental: it runs rounds of ROUND more trials per (task, variant, seed) until
# MAX_TRIALS or the wall-clock DEADLINE (unix seconds), so stopping any time leaves a balanced table.
#   usage: DEADLINE=$(( $(date +%s) + 3600 )) scripts/experiments/vmpc_all.sh MODEL_RUN...
# Output: runs/vmpc/<name>/{trials.jsonl,success.md,success.csv,success.png}.
# BASELINES="" skips the random and oracle rows (e.g. in a second instance on another PORT);
# RAYON_NUM_THREADS sets the server's compute threads; REWARD_FIELD picks what is maximised.
# Rounds after the first run only LATER_TASKS (default: the drawer and faucet tasks; at G = 32
# uniform random shooting almost never yields a successful cup candidate, so more cup trials
# measure nothing: even the oracle fails when no candidate succeeds).
set -euo pipefail
cd "$(dirname "$0")/../.."
RUNS=${RUNS:-runs}
PY=${PY:-.venv/bin/python}
G=${G:-32}
SEEDS=${SEEDS:-0 1}
ROUND=${ROUND:-2}
MAX_TRIALS=${MAX_TRIALS:-50}
DEADLINE=${DEADLINE:-0}
PORT=${PORT:-50181}
export MUJOCO_GL=${MUJOCO_GL:-egl}
eval_args=(--candidates "$G" --seeds $SEEDS)
REWARD_FIELD=${REWARD_FIELD:-reward}
past() { [ "$DEADLINE" -gt 0 ] && [ "$(date +%s)" -ge "$DEADLINE" ]; }
ALL_TASKS="close_drawer move_faucet_handle push_cup_left_to_right push_cup_away"
LATER_TASKS=${LATER_TASKS:-close_drawer move_faucet_handle}
for ((n = ROUND; n <= MAX_TRIALS; n += ROUND)); do
  if [ "$n" -le "$ROUND" ]; then tasks=$ALL_TASKS; else tasks=$LATER_TASKS; fi
  for src in ${BASELINES-random oracle}; do
    past && exit 0
    "$PY" -m adapt2reward_sim.metaworld.evaluate --source "$src" --trials "$n" "${eval_args[@]}" \
      --tasks $tasks \
      --variants train test1 test2 test3 --out "$RUNS/vmpc/$src" > "$RUNS/vmpc-$src.log" 2>&1
  done
  for run in "$@"; do
    past && exit 0
    name=$(basename "$run")
    case $name in task-*) variants=(train) ;; *) variants=(test1 test2 test3) ;; esac
    A2R_METRICS_ADDR=off ./target/release/a2r-server --addr "127.0.0.1:$PORT" --model-dir "$run/model" \
      > "$RUNS/vmpc-$name.server.log" 2>&1 &
    pid=$!
    "$PY" -m adapt2reward_sim.metaworld.evaluate --source server --addr "127.0.0.1:$PORT" \
      --trials "$n" "${eval_args[@]}" --variants "${variants[@]}" --out "$RUNS/vmpc/$name" \
      --tasks $tasks \
      --reward-field "$REWARD_FIELD" \
      >> "$RUNS/vmpc-$name.log" 2>&1 || { kill "$pid"; wait "$pid" || true; exit 1; }
    kill -TERM "$pid"; wait "$pid" || true
  done
  echo "round done: $n trials per task, variant and seed"
done
