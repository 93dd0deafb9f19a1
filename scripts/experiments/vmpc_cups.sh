#!/usr/bin/env bash
# Issue 9's closed loop on the cup tasks, with a planner strong enough that the oracle succeeds:
# G candidates (default 300) of piecewise-constant actions (`--proposal smooth`), CEM_ITERS
# (default 2) CEM rounds, every candidate rolled out in MuJoCo's C rollout (batch_rollout.py,
# the cup tasks' per-step tracks recomputed from its states). Rows: the oracle (the ceiling:
# is the planner strong enough?), random (the floor), and each MODEL_DIR given, served by its
# own a2r-server, in test1-test3 × SEEDS × TRIALS. Resumable (finished trials are skipped).
#   usage: scripts/experiments/vmpc_cups.sh [MODEL_DIR...]   (e.g. models/adapt2reward-metaworld)
# Output: $RUNS/vmpc-cups/<row>/{trials.jsonl,success.md,success.csv,success.png}.
# ROWS="oracle random" picks the baseline rows (default both); MODEL_TRIALS (default TRIALS)
# the trials of the model rows, which render and score every candidate (minutes per plan here).
# REWARD_FIELD=success_probability has the model rows plan by the success probability instead of
# the reward (v·t); their output directory is then <model>-success_probability.
set -euo pipefail
cd "$(dirname "$0")/../.."
RUNS=${RUNS:-runs}
PY=${PY:-.venv/bin/python}
BIN=${BIN:-./target/release}
G=${G:-300}
CEM_ITERS=${CEM_ITERS:-2}
SEEDS=${SEEDS:-0 1}
TRIALS=${TRIALS:-2}
MODEL_TRIALS=${MODEL_TRIALS:-$TRIALS}
PORT=${PORT:-50183}
THREADS=${THREADS:-2}
REWARD_FIELD=${REWARD_FIELD:-reward}
export MUJOCO_GL=${MUJOCO_GL:-egl}
TASKS=(push_cup_away push_cup_left_to_right)
common=(--tasks "${TASKS[@]}" --variants test1 test2 test3 --seeds $SEEDS --candidates "$G"
  --cem-iterations "$CEM_ITERS" --proposal smooth --rollout-threads "$THREADS")
out="$RUNS/vmpc-cups"
mkdir -p "$out"
for row in ${ROWS-oracle random}; do
  s=$SECONDS
  "$PY" -m adapt2reward_sim.metaworld.evaluate --source "$row" --trials "$TRIALS" "${common[@]}" \
    --out "$out/$row" > "$out/$row.log" 2>&1
  echo "$row: $((SECONDS - s)) s"; tail -n 8 "$out/$row/success.md"
done
for dir in "$@"; do
  name=$(basename "$dir")
  [ "$REWARD_FIELD" = reward ] || name="$name-$REWARD_FIELD"
  A2R_METRICS_ADDR=off "$BIN/a2r-server" --addr "127.0.0.1:$PORT" --model-dir "$dir" \
    > "$out/$name.server.log" 2>&1 &
  pid=$!
  s=$SECONDS
  "$PY" -m adapt2reward_sim.metaworld.evaluate --source server --addr "127.0.0.1:$PORT" \
    --trials "$MODEL_TRIALS" --reward-field "$REWARD_FIELD" "${common[@]}" --out "$out/$name" \
    > "$out/$name.log" 2>&1 \
    || { kill "$pid"; wait "$pid" || true; exit 1; }
  kill "$pid"; wait "$pid" || true
  echo "$name: $((SECONDS - s)) s"; tail -n 8 "$out/$name/success.md"
done
