#!/usr/bin/env bash
# Issue 9: robust reward models and their measurements, resumable (rerun to continue).
#   1. held-out episodes of the 4 target tasks in train/test1-3 × scene seeds 0-2 (8 + 8 each,
#      attempt seeds 100 + scene seed), frames 3, 8, 15 of each segment ($DATA/heldout);
#   2. models trained on the randomised scenes ($DATA/randomized, collect_randomized.sh) with
#      cached augmented copies (crop, colour, perspective warp + rotation) — one per sampling
#      rule in RULES;
#   3. `a2r eval` of each on $DATA/heldout, and the camera sweep (sweep.py score) of each, the
#      committed paper-protocol default (models/adapt2reward-metaworld) included.
# Output: runs/<name>/ (model, eval), runs/sweep/<name>/ (auc.csv, auc.md, auc.png).
# SKIP_HELDOUT=1 skips step 1 (collected elsewhere); TRAIN_ONLY=1 stops after step 2.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
SWEEP=${SWEEP:-data/sweep}
RUNS=${RUNS:-runs}
PY=${PY:-.venv/bin/python}
EPOCHS=${EPOCHS:-8}
STEPS=${STEPS:-100}
AUG=${AUG:-2}
SIZE=${SIZE:-112x84}
RULES=${RULES:-segment-middle segment-end}
PORT=${PORT:-50191}
A2R=./target/release/a2r
export MUJOCO_GL=${MUJOCO_GL:-egl}
TASKS=(close_drawer move_faucet_handle push_cup_away push_cup_left_to_right)
INSTR=("closing drawer" "moving the handle of the faucet" "moving cup away from the camera" "pushing cup from left to right")
mkdir -p "$RUNS/sweep"

if [ -z "${SKIP_HELDOUT:-}" ]; then
  for v in train test1 test2 test3; do
    for t in "${TASKS[@]}"; do
      for sc in 0 1 2; do
        "$PY" -m adapt2reward_sim.metaworld.collect --task "$t" --variant "$v" --scene-seed "$sc" \
          --seed $((100 + sc)) --successes 8 --failures 8 --segment-frames 3,8,15 \
          --out "$DATA/heldout" 2>&1 | tail -n 1
      done
    done
  done
fi

w=${SIZE%x*}; h=${SIZE#*x}
targs=(); for t in "${INSTR[@]}"; do targs+=(--task "$t"); done
models=("default=models/adapt2reward-metaworld")
for rule in $RULES; do
  base="$RUNS/base-$SIZE-$rule"
  [ -f "$base/model.json" ] || "$A2R" init-model --out "$base" --image-width "$w" --image-height "$h" \
    --sampling "$rule" --model-id "dinov2-s-minilm-$SIZE-$rule-untrained"
  run="$RUNS/rand-a2r-$SIZE-aug$AUG-$rule"
  if [ ! -f "$run/model/model.json" ]; then
    s=$SECONDS
    "$A2R" train --base-model "$base" --robot-data "$DATA/randomized" "${targs[@]}" \
      --variant randomized --out "$run" --cache-dir "$RUNS/cache-rand" --no-temporal-jitter \
      --epochs "$EPOCHS" --steps-per-epoch "$STEPS" --seed 0 --cached-augmentations "$AUG" \
      --model-id "a2r-metaworld-$(basename "$run")" --resume > "$run.train.log" 2>&1
    echo "trained $run in $((SECONDS - s)) s"
  fi
  models+=("$(basename "$run")=$run/model")
done
[ -n "${TRAIN_ONLY:-}" ] && exit 0

for m in "${models[@]}"; do
  name=${m%%=*}; dir=${m#*=}
  out="$RUNS/eval9-$name"
  if [ ! -f "$out/report.json" ]; then
    "$A2R" eval --model-dir "$dir" --data "$DATA/heldout" --out "$out" \
      --cache-dir "$RUNS/cache-heldout" > "$out.log" 2>&1
    echo "evaluated $name"
  fi
  if [ ! -f "$RUNS/sweep/$name/run.json" ] || [ -n "${RESCORE:-}" ]; then
    ./target/release/a2r-server --addr "127.0.0.1:$PORT" --model-dir "$dir" \
      > "$RUNS/sweep-$name.server.log" 2>&1 &
    pid=$!
    "$PY" -m adapt2reward_sim.metaworld.sweep score --data "$SWEEP" --addr "127.0.0.1:$PORT" \
      --out "$RUNS/sweep/$name" --label "$name" > "$RUNS/sweep-$name.log" 2>&1 \
      || { kill "$pid"; wait "$pid" || true; tail -5 "$RUNS/sweep-$name.log"; exit 1; }
    kill "$pid"; wait "$pid" || true
    tail -n 1 "$RUNS/sweep-$name.log"
  fi
done
"$PY" -m adapt2reward_sim.metaworld.sweep report --runs "$RUNS"/sweep/*/ --out "$RUNS/sweep"
