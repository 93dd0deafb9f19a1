#!/usr/bin/env bash
# Issue 9: hard examples from the planner's own candidate sets (metaworld.mine): in randomised
# training scenes (the held-out camera band and the test colour schemes excluded, as
# collect_randomized.sh; start states apart from every evaluation's), G = 32 planner proposals
# per set scored by MODEL served on 127.0.0.1:$PORT, the 3 best-scored failures and the 3
# worst-scored successes of each set kept. The drawer and the faucet get uniform proposals (what
# their closed loop uses), the cup tasks smooth ones. Resumable (rerun to continue).
# Output: $OUT (default $DATA/hard); sets-<task>.jsonl has every set's scores and outcomes.
# ROUND=r seeds another round (e.g. mined with the model fine-tuned on round 0).
# CEM=N widens each set by mine's two CEM groups of N candidates (the reward's refit and the
# oracle's last round; --cem); KEEP=k candidates of each outcome kept (default 3); ONLY="task …"
# mines only those tasks.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
PY=${PY:-.venv/bin/python}
BIN=${BIN:-./target/release}
# Round 0 was mined with the 8x6 model (robust.sh's mix-a2r-112x84-aug2-regions8x6, the committed
# default until the ranking fine-tune on these sets replaced it); MODEL=models/adapt2reward-metaworld
# mines with today's default.
MODEL=${MODEL:-runs/mix-a2r-112x84-aug2-regions8x6/model}
OUT=${OUT:-$DATA/hard}
PORT=${PORT:-50199}
ROUND=${ROUND:-0}
SETS_DRAWER=${SETS_DRAWER:-100}
SETS_OTHER=${SETS_OTHER:-40}
CEM=${CEM:-0}
KEEP=${KEEP:-3}
ONLY=${ONLY:-}
export MUJOCO_GL=${MUJOCO_GL:-egl}
A2R_METRICS_ADDR=off "$BIN/a2r-server" --addr "127.0.0.1:$PORT" --model-dir "$MODEL" \
  > "$OUT.server.log" 2>&1 &
pid=$!
trap 'kill $pid; wait $pid || true' EXIT
mine() {
  local task=$1 sets=$2 proposal=$3 s=$SECONDS
  [ -z "$ONLY" ] || [[ " $ONLY " == *" $task "* ]] || return 0
  "$PY" -m adapt2reward_sim.metaworld.mine --addr "127.0.0.1:$PORT" --task "$task" \
    --sets "$sets" --proposal "$proposal" --candidates 32 --keep "$KEEP" --seed "$ROUND" \
    --cem "$CEM" --out "$OUT" 2>&1 | tail -n 1
  echo "mined $task: $((SECONDS - s)) s"
}
mkdir -p "$OUT"
mine close_drawer "$SETS_DRAWER" uniform
mine move_faucet_handle "$SETS_OTHER" uniform
mine push_cup_away "$SETS_OTHER" smooth
mine push_cup_left_to_right "$SETS_OTHER" smooth
