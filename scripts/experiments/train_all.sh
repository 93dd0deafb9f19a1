#!/usr/bin/env bash
# Issue 5's models, each with the same budget (EPOCHS x STEPS steps of 8 successes + 8 failures),
# resumable (a rerun continues from the last epoch checkpoint; finished runs are skipped), then
# `a2r eval` of each on the held-out episodes of all seven tasks in all four scene variants.
#   usage: scripts/experiments/train_all.sh [SIZE ...]   (default: 168x112; e.g. 112x84)
# Runs: runs/<split>-<kind>-<size>/ for split in env (4 target tasks) and task (3 training tasks),
# kind in a2r (failure prompts, CDC + VLC + fVLC), bce (no prompts, CDC + VLC + BCE) and nofail
# (no failure data, CDC + VLC). Frame tokens of the frozen DINOv2 are cached in runs/cache.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
RUNS=${RUNS:-runs}
EPOCHS=${EPOCHS:-8}
STEPS=${STEPS:-100}
SPLITS=${SPLITS:-env task}
KINDS=${KINDS:-a2r bce nofail}
# AUG=N caches N augmented copies of every video (random crop + colour jitter, drawn once per
# copy) and trains on them with the clean one; the run names get an -augN suffix.
AUG=${AUG:-0}
# NO_EVAL=1 trains only (e.g. while the held-out episodes are still being collected).
A2R=./target/release/a2r
mkdir -p "$RUNS"
ENV_TASKS=("closing drawer" "moving cup away from the camera" "moving the handle of the faucet" "pushing cup from left to right")
TASK_TASKS=("opening drawer" "pushing cup from right to left" "poking cup so lightly that it doesn't or almost doesn't move")
SIZES=("${@:-168x112}")
for size in "${SIZES[@]}"; do
  w=${size%x*}; h=${size#*x}
  base="$RUNS/base-$size"
  [ -f "$base/model.json" ] || "$A2R" init-model --out "$base" --image-width "$w" --image-height "$h" \
    --model-id "dinov2-s-minilm-$size-untrained"
  for split in $SPLITS; do
    if [ "$split" = env ]; then tasks=("${ENV_TASKS[@]}"); else tasks=("${TASK_TASKS[@]}"); fi
    targs=(); for t in "${tasks[@]}"; do targs+=(--task "$t"); done
    for kind in $KINDS; do
      case $kind in
        a2r) extra=() ;;
        bce) extra=(--no-failure-prompts --loss-weights 1,1,0,1) ;;
        nofail) extra=(--no-failure-data --no-failure-prompts) ;;
      esac
      run="$RUNS/$split-$kind-$size"; [ "$AUG" -gt 0 ] && run="$run-aug$AUG"
      if [ ! -f "$run/model/model.json" ]; then
        s=$SECONDS
        "$A2R" train --base-model "$base" --robot-data "$DATA/train" "${targs[@]}" --variant train \
          --out "$run" --cache-dir "$RUNS/cache" --no-temporal-jitter --epochs "$EPOCHS" \
          --steps-per-epoch "$STEPS" --seed 0 --model-id "a2r-metaworld-$(basename "$run")" \
          --cached-augmentations "$AUG" \
          --resume "${extra[@]}" > "$run.train.log" 2>&1
        echo "trained $run in $((SECONDS - s)) s"
      fi
      if [ -z "${NO_EVAL:-}" ] && [ ! -f "$run/eval/report.json" ]; then
        s=$SECONDS
        "$A2R" eval --model-dir "$run/model" --data "$DATA/heldout" --out "$run/eval" \
          --cache-dir "$RUNS/cache" > "$run.eval.log" 2>&1
        echo "evaluated $run in $((SECONDS - s)) s"
      fi
    done
  done
done
