#!/usr/bin/env bash
# Issue 9: weight-space interpolation between the 8x6 model and its ranking fine-tune (the
# committed default), WiSE-FT style (Wortsman et al., "Robust fine-tuning of zero-shot models",
# 2022): adapter = (1 - A) * 8x6 + A * default, for each A in $ALPHAS, written by
# `a2r average-models`, then measured as every model of robust.sh is: `a2r eval` on the
# held-out episodes, the camera sweep through the server, and the planner's view
# (ranking.sh). Resumable (rerun to continue: what exists is kept).
# Needs the 8x6 model: `MODELS=mix-a2r-112x84-aug2-regions8x6 TRAIN_ONLY=1 SKIP_HELDOUT=1
# scripts/experiments/robust.sh` (the committed default's base, trained again from the same
# data and seed), the held-out episodes ($DATA/heldout) and the sweep ($SWEEP).
# Output: runs/soup-A/ (model), runs/eval9-soup-A/, runs/sweep/soup-A/, runs/ranking/soup-A/.
# BASE86=DIR NAME=N mixes another model of the default's lineage with the default instead (e.g.
# BASE86=runs/rank2-ft-a2r-112x84/model NAME=soup2: the second mining round's fine-tune), the
# outputs then named N-A.
set -euo pipefail
cd "$(dirname "$0")/../.."
DATA=${DATA:-data/metaworld}
SWEEP=${SWEEP:-data/sweep}
RUNS=${RUNS:-runs}
PY=${PY:-.venv/bin/python}
BIN=${BIN:-./target/release}
A2R=$BIN/a2r
PORT=${PORT:-50195}
ALPHAS=${ALPHAS:-0.5}
BASE86=${BASE86:-$RUNS/mix-a2r-112x84-aug2-regions8x6/model}
DEFAULT=${DEFAULT:-models/adapt2reward-metaworld}
STEPS=${STEPS:-eval sweep ranking}
NAME=${NAME:-soup}
export MUJOCO_GL=${MUJOCO_GL:-egl}
. scripts/experiments/sweep_score.sh
[ -f "$BASE86/model.json" ] || { echo "soup: no 8x6 model at $BASE86 (see the header)" >&2; exit 1; }
has() { case " $STEPS " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }
mkdir -p "$RUNS/sweep" "$RUNS/ranking"
for a in $ALPHAS; do
  name="$NAME-$a"
  dir="$RUNS/$name"
  if [ ! -f "$dir/model.json" ]; then
    b=$("$PY" -c "print(1 - float('$a'))")
    "$A2R" average-models --model "$BASE86=$b" --model "$DEFAULT=$a" --out "$dir" \
      --model-id "a2r-metaworld-$name"
  fi
  if has eval && [ ! -f "$RUNS/eval9-$name/report.json" ]; then
    "$A2R" eval --model-dir "$dir" --data "$DATA/heldout" --out "$RUNS/eval9-$name" \
      --cache-dir "$RUNS/cache-heldout" > "$RUNS/eval9-$name.log" 2>&1
    head -n 1 "$RUNS/eval9-$name/report.md"
  fi
  if has sweep && [ ! -f "$RUNS/sweep/$name/run.json" ]; then
    sweep_score "$dir" "$SWEEP" "$RUNS/sweep/$name" "$name" "$RUNS/sweep-$name" || exit 1
    tail -n 1 "$RUNS/sweep-$name.log"
  fi
  if has ranking && [ ! -f "$RUNS/ranking/$name/ranking.md" ]; then
    PORT=$((PORT + 1)) scripts/experiments/ranking.sh "$name" "$dir"
  fi
done
