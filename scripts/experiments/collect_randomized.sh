#!/usr/bin/env bash
# Issue 9's training data: the 4 target tasks in randomised scenes (appearance.random_scene: a
# camera anywhere within ±120° azimuth of the training camera except the held-out band
# 40°..80°, elevation -15°..-65°, distance 0.8-1.8 m, look-at jitter; random colour schemes
# other than the test variants'; random lighting; random object shift). Cup directions follow
# each episode's camera. Seeded and resumable (rerun to continue). 12 frames per episode: env
# frames 3, 8, 15 of each of the 4 segments, so both sampling rules (segment middles 8, 23, 38,
# 53; segment ends 15, 30, 45, 60) find their exact frames. Output: $DATA/randomized.
# TRAIN_CAMERA=M also writes M successes + M failures per task from the training scene (the
# training camera, MetaWorld's colours; variant `train`, attempt seed 0) into the same directory,
# so that one run can train on both (`--variant randomized --variant train`).
# SEED=S (default 0) seeds the randomised episodes (ids `<task>-randomized-s<S>-…`): another
# seed gives other scenes, e.g. `DATA=data/metaworld-extra SEED=1` for more training data
# (robust.sh merges it).
# MARGIN=AZ,EL,DIST widens the randomised cameras' range beyond the sweep's by that much on each
# side (collect.py --camera-margin; the held-out band still excluded), e.g. MARGIN=20,10,0.1:
# azimuth ±140°, elevation -75°..-5°, distance 0.7-1.9 m.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
PY=${PY:-.venv/bin/python}
N=${N:-200}
SEED=${SEED:-0}
TRAIN_CAMERA=${TRAIN_CAMERA:-0}
MARGIN=${MARGIN:-}
export MUJOCO_GL=${MUJOCO_GL:-egl}
TASKS=(close_drawer move_faucet_handle push_cup_away push_cup_left_to_right)
for t in "${TASKS[@]}"; do
  s=$SECONDS
  "$PY" -m adapt2reward_sim.metaworld.collect --task "$t" --randomize --segment-frames 3,8,15 \
    --successes "$N" --failures "$N" --seed "$SEED" ${MARGIN:+--camera-margin "$MARGIN"} \
    --out "$DATA/randomized" 2>&1 | tail -n 1
  echo "randomized $t: $((SECONDS - s)) s"
done
if [ "$TRAIN_CAMERA" -gt 0 ]; then
  for t in "${TASKS[@]}"; do
    s=$SECONDS
    "$PY" -m adapt2reward_sim.metaworld.collect --task "$t" --variant train --segment-frames 3,8,15 \
      --successes "$TRAIN_CAMERA" --failures "$TRAIN_CAMERA" --seed 0 --out "$DATA/randomized" 2>&1 | tail -n 1
    echo "training camera $t: $((SECONDS - s)) s"
  done
fi
