#!/usr/bin/env bash
# Issue 11's Concept2Robot-style pipeline, each stage resumable (a rerun skips what is done):
#   1. collect: 60 successes + 60 failures of each of the 12 training tasks (training camera),
#      and held-out episodes (fresh seeds) of all 17 tasks in all four variants;
#   2. train: a reward model on the 12 training tasks (failure prompts, CDC + VLC + fVLC);
#   3. eval: `a2r eval` of it on the held-out episodes (AUC per task and variant);
#   4. rl: the DDPG + CEM client on the tasks of the paper's tables with the server's reward
#      (with and without CEM), the hand-crafted reward and a random one; then the table.
#   usage: scripts/experiments/c2r.sh [collect|train|eval|rl|table ...]   (default: all)
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/c2r}
RUNS=${RUNS:-runs}
PY=${PY:-$PWD/.venv/bin/python}
A2R=${A2R:-./target/release/a2r}
STEPS=${STEPS:-100}
EPOCHS=${EPOCHS:-4}
EPISODES=${EPISODES:-384}
TRIALS=${TRIALS:-50}
ALL="server server-nocem handcrafted random"
# variant task rewards: the paper's tables (seen and unseen tasks with every reward; viewpoint,
# distractors and changed objects: the server's reward against the hand-crafted one).
RL_PLAN=${RL_PLAN:-"train push_box_left_to_right $ALL
train push_box_onto_book $ALL
train move_book_up $ALL
train move_box_up $ALL
train push_cup_right_to_left $ALL
viewpoint push_box_left_to_right server handcrafted
viewpoint move_book_up server handcrafted
viewpoint move_book_down server handcrafted
distractors push_box_left_to_right server handcrafted
distractors move_box_away_from_box server handcrafted
distractors move_box_closer_to_box server handcrafted
objects push_cup_left_to_right server handcrafted
objects move_box_up server handcrafted
objects move_box_down server handcrafted"}
MODEL=$RUNS/c2r-a2r-112x84/model
stages=("${@:-collect train eval rl table}")
has() { [[ " ${stages[*]} " == *" $1 "* ]]; }

if has collect; then
  (cd client/python && "$PY" -m adapt2reward_sim.c2r.collect --out "../../$DATA/train" \
    --tasks train --variants train --successes 60 --failures 60 --seed 0)
  (cd client/python && "$PY" -m adapt2reward_sim.c2r.collect --out "../../$DATA/heldout" \
    --tasks all --variants train viewpoint distractors objects --successes 4 --failures 4 --seed 1)
fi

if has train && [ ! -f "$MODEL/model.json" ]; then
  base=$RUNS/c2r-base-112x84
  [ -f "$base/model.json" ] || "$A2R" init-model --out "$base" --image-width 112 \
    --image-height 84 --model-id dinov2-s-minilm-112x84-untrained
  targs=()
  while IFS= read -r t; do targs+=(--task "$t"); done < <(cd client/python && "$PY" -c \
    'from adapt2reward_sim.c2r import TASKS, TRAIN_TASKS; print("\n".join(TASKS[k].instruction for k in TRAIN_TASKS))')
  "$A2R" train --base-model "$base" --robot-data "$DATA/train" "${targs[@]}" --variant train \
    --out "$RUNS/c2r-a2r-112x84" --cache-dir "$RUNS/cache-c2r" --no-temporal-jitter \
    --epochs "$EPOCHS" --steps-per-epoch "$STEPS" --seed 0 --model-id a2r-c2r-112x84 --resume
fi

if has eval && [ ! -f "$RUNS/c2r-a2r-112x84/eval/report.json" ]; then
  "$A2R" eval --model-dir "$MODEL" --data "$DATA/heldout" --out "$RUNS/c2r-a2r-112x84/eval" \
    --cache-dir "$RUNS/cache-c2r"
fi

if has rl; then
  log=$RUNS/c2r-rl/server.log; mkdir -p "$RUNS/c2r-rl"
  rm -f "$RUNS/c2r-rl/addr"
  ./target/release/a2r-server --model-dir "$MODEL" --addr 127.0.0.1:50071 --metrics-addr off \
    --bound-addr-file "$RUNS/c2r-rl/addr" > "$log" 2>&1 &
  srv=$!; trap 'kill $srv 2>/dev/null || true' EXIT
  for _ in $(seq 120); do [ -s "$RUNS/c2r-rl/addr" ] && break; sleep 1; done
  while read -r variant task sources; do
    [ -z "$variant" ] && continue
    for src in $sources; do
      out=$RUNS/c2r-rl/$task-$variant-$src
      [ -f "$out/eval.json" ] && continue
      extra=(); reward=${src%-nocem}; [ "$src" = server-nocem ] && extra=(--no-cem)
      (cd client/python && "$PY" -m adapt2reward_sim.c2r.rl --task "$task" --variant "$variant" \
        --reward "$reward" --server 127.0.0.1:50071 --episodes "$EPISODES" \
        --eval-trials "$TRIALS" --out "../../$out" --resume "${extra[@]}") 2> "$out.log" || \
        { echo "failed: $out (see $out.log)"; continue; }
      echo "done $out: $(tail -1 "$out.log")"
    done
  done <<< "$RL_PLAN"
fi

if has table; then
  (cd client/python && "$PY" -m adapt2reward_sim.c2r.table --runs "../../$RUNS/c2r-rl" \
    --out ../../docs/results/c2r)
fi
