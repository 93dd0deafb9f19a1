#!/usr/bin/env bash
# Issue 9: episodes of what a visual-MPC plan proposes (collect.py --kinds planner: an
# independent uniform action in [-1, 1] per frame, as vmpc.proposals "uniform"), in randomised
# scenes (the held-out camera band and the test colour schemes excluded, as
# collect_randomized.sh), labelled by the criterion. Planners ask the reward to rank exactly such
# candidates; none of the other kinds looks like them. The drawer and the faucet get N successes
# + N failures; the cup tasks, whose uniform candidates almost never succeed, N failures.
# Seeded (SEED, default 2: ids unlike collect_randomized.sh's), resumable. Output: $DATA/planner.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
PY=${PY:-.venv/bin/python}
N=${N:-100}
SEED=${SEED:-2}
export MUJOCO_GL=${MUJOCO_GL:-egl}
for t in close_drawer move_faucet_handle push_cup_away push_cup_left_to_right; do
  s=$SECONDS
  case $t in push_cup_*) ns=0 ;; *) ns=$N ;; esac
  "$PY" -m adapt2reward_sim.metaworld.collect --task "$t" --randomize --kinds planner \
    --segment-frames 3,8,15 --successes "$ns" --failures "$N" --seed "$SEED" \
    --out "$DATA/planner" 2>&1 | tail -n 1
  echo "planner $t: $((SECONDS - s)) s"
done
