#!/usr/bin/env bash
# Issue 5's MetaWorld data, seeded and resumable (rerun to continue where it stopped).
#   train:   280 successes + 280 failures per task, scene `train`, attempt seed 0.
#   heldout: per task and variant (train, test1-3) and scene seed 0-2, 8 + 8 episodes
#            (attempt seeds 100 + scene seed, so nothing is shared with `train`).
# 12 frames per episode: 3 per segment of the model's T = 4, whose middles are the frames the
# visual-MPC loop renders. Output: $DATA/train and $DATA/heldout (docs/datasets.md format).
# Measured on the 2-core CPU: see README "Results" (timings are printed per block).
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
PY=${PY:-.venv/bin/python}
export MUJOCO_GL=${MUJOCO_GL:-egl}
TASKS=(close_drawer push_cup_away move_faucet_handle push_cup_left_to_right open_drawer push_cup_right_to_left poke_cup)
collect() { "$PY" -m adapt2reward_sim.metaworld.collect --frames-per-segment 3 "$@"; }
for t in "${TASKS[@]}"; do
  s=$SECONDS
  collect --task "$t" --variant train --successes 280 --failures 280 --seed 0 --out "$DATA/train" 2>&1 | tail -n 1
  echo "train $t: $((SECONDS - s)) s"
done
for v in train test1 test2 test3; do
  for t in "${TASKS[@]}"; do
    s=$SECONDS
    for sc in 0 1 2; do
      collect --task "$t" --variant "$v" --scene-seed "$sc" --seed $((100 + sc)) \
        --successes 8 --failures 8 --out "$DATA/heldout" 2>&1 | tail -n 1
    done
    echo "heldout $v $t: $((SECONDS - s)) s"
  done
done
