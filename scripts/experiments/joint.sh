#!/usr/bin/env bash
# Issue 11, part 2: one reward model for both domains. The MetaWorld data of the default model
# (4 tasks, randomised scenes + the training camera: collect_randomized.sh with TRAIN_CAMERA=120)
# and the 12 Concept2Robot-style training tasks (c2r.sh collect) are merged into one dataset, so
# CDC pulls together the successes of one instruction across the two embodiments ("pushing cup
# from left to right" is a task of both) and the C2R scenes are the cross-domain data that the
# paper's human videos would have been. The default's architecture (region tokens 4x3), no
# cached augmented copies (the default has 2; caching 3 copies of 4,000 episodes takes over an
# hour on 2 cores: AUG=2 restores it), 1,200 steps instead of 800 for 4x the tasks. Then every
# model on both domains' held-out sets: the joint model, the C2R-only model (c2r.sh train) and
# the committed default.
#   1. merge  data/metaworld/randomized + data/c2r/train -> data/joint (hard links)
#   2. train  runs/joint-a2r-112x84
#   3. eval   a2r eval on data/metaworld/heldout (robust.sh) and data/c2r/heldout, and the
#             MetaWorld camera sweep (data/sweep), for joint, c2r-only and default
#   4. table  docs/results/joint/{summary.md,summary.csv,summary.png}
#   5. rl     the RL client with the joint model's reward on three C2R cells ($RUNS/c2r-rl-joint)
# usage: scripts/experiments/joint.sh [merge|train|eval|table|rl ...]   (default: all); resumable.
set -euo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-$PWD/.venv/bin/python}
BIN=${BIN:-./target/release}
A2R=$BIN/a2r
RUNS=${RUNS:-runs}
EPOCHS=${EPOCHS:-8}
STEPS=${STEPS:-150}
AUG=${AUG:-0}
PORT=${PORT:-50193}
export MUJOCO_GL=${MUJOCO_GL:-egl}
. scripts/experiments/sweep_score.sh
JOINT=$RUNS/joint-a2r-112x84
stages=("${@:-merge train eval table rl}")
has() { [[ " ${stages[*]} " == *" $1 "* ]]; }

if has merge; then
  "$PY" scripts/experiments/merge_episodes.py --out data/joint data/metaworld/randomized \
    data/c2r/train
fi

if has train && [ ! -f "$JOINT/model/model.json" ]; then
  base=$RUNS/base-112x84-segment-middle-regions4x3
  [ -f "$base/model.json" ] || "$A2R" init-model --out "$base" --image-width 112 --image-height 84 \
    --sampling segment-middle --region-grid 4x3 --model-id dinov2-s-minilm-112x84-untrained
  targs=()
  while IFS= read -r t; do targs+=(--task "$t"); done < <(cd client/python && "$PY" -c '
from adapt2reward_sim.c2r import TASKS, TRAIN_TASKS
mw = ["closing drawer", "moving the handle of the faucet", "moving cup away from the camera",
      "pushing cup from left to right"]
print("\n".join(dict.fromkeys(mw + [TASKS[k].instruction for k in TRAIN_TASKS])))')
  s=$SECONDS
  "$A2R" train --base-model "$base" --robot-data data/joint "${targs[@]}" \
    --variant randomized --variant train --out "$JOINT" --cache-dir "$RUNS/cache-joint-regions" \
    --no-temporal-jitter --epochs "$EPOCHS" --steps-per-epoch "$STEPS" --seed 0 \
    --cached-augmentations "$AUG" --model-id a2r-joint-112x84 --resume > "$JOINT.train.log" 2>&1
  echo "trained $JOINT in $((SECONDS - s)) s"
fi

models=("joint=$JOINT/model" "default=models/adapt2reward-metaworld")
[ -f "$RUNS/c2r-a2r-112x84/model/model.json" ] && models+=("c2r=$RUNS/c2r-a2r-112x84/model")
if has eval; then
  for m in "${models[@]}"; do
    name=${m%%=*}; dir=${m#*=}
    [ -f "$dir/model.json" ] || { echo "skipped $name: no $dir/model.json yet"; continue; }
    out=$RUNS/joint-eval/$name; mkdir -p "$out"
    # Frame tokens are cached per dataset (the cache's directories name each model's pooling).
    [ -f "$out/metaworld/report.json" ] || "$A2R" eval --model-dir "$dir" \
      --data data/metaworld/heldout --out "$out/metaworld" \
      --cache-dir "$RUNS/cache-heldout" > "$out/metaworld.log" 2>&1
    [ -f "$out/c2r/report.json" ] || "$A2R" eval --model-dir "$dir" --data data/c2r/heldout \
      --out "$out/c2r" --cache-dir "$RUNS/cache-c2r-heldout" > "$out/c2r.log" 2>&1
    [ -f "$out/sweep/run.json" ] || sweep_score "$dir" data/sweep "$out/sweep" "$name" \
      "$out/sweep" || exit 1
    echo "evaluated $name"
  done
fi

if has table; then
  margs=(); for m in "${models[@]}"; do margs+=("${m%%=*}=$RUNS/joint-eval/${m%%=*}"); done
  "$PY" -m adapt2reward_sim.c2r.joint_table --out docs/results/joint "${margs[@]}"
fi

# The DDPG + CEM client with the joint model's reward on the C2R cells where the C2R-only
# model's reward taught nothing (README, the RL table): one training seed each.
if has rl; then
  out=$RUNS/c2r-rl-joint; mkdir -p "$out"
  "$BIN/a2r-server" --model-dir "$JOINT/model" --addr "127.0.0.1:$PORT" --metrics-addr off \
    > "$out/server.log" 2>&1 &
  srv=$!; trap 'kill $srv 2>/dev/null || true' EXIT
  for cell in "viewpoint push_box_left_to_right" "objects push_cup_left_to_right" \
      "distractors move_box_away_from_box"; do
    read -r variant task <<< "$cell"
    run=$out/$task-$variant-server
    [ -f "$run/eval.json" ] && continue
    (cd client/python && "$PY" -m adapt2reward_sim.c2r.rl --task "$task" --variant "$variant" \
      --reward server --server "127.0.0.1:$PORT" --episodes 384 --eval-trials 50 \
      --out "../../$run" --resume) 2> "$run.log"
    echo "done $run: $(tail -1 "$run.log")"
  done
fi
