#!/usr/bin/env bash
# Issue 9: robust reward models and their measurements, resumable (rerun to continue).
#   1. held-out episodes of the 4 target tasks in train/test1-3 × scene seeds 0-2 (8 + 8 each,
#      attempt seeds 100 + scene seed), frames 3, 8, 15 of each segment ($DATA/heldout);
#   2. models trained on the randomised scenes ($DATA/randomized, collect_randomized.sh): the
#      [CLS, mean patch] model with 2 cached augmented copies (crop, colour, perspective warp +
#      rotation), region-token models (4x3 and 8x6 regions), the drawer-ranking diagnostics
#      without region tokens, and (finetune) the 8x6 model fine-tuned on the training camera's
#      episodes alone;
#   3. `a2r eval` of each on $DATA/heldout, and the camera sweep (sweep.py score) of each, the
#      committed paper-protocol model (models/adapt2reward-metaworld-paper) included.
# Output: runs/<name>/ (model, eval), runs/sweep/<name>/ (auc.csv, auc.md, auc.png).
# SKIP_HELDOUT=1 skips step 1 (collected elsewhere); TRAIN_ONLY=1 stops after step 2;
# SKIP_COMMITTED=1 measures only the trained models.
# MODELS="name …" trains and measures only those models (default: all); the committed models
# (paper protocol, and the default) are measured too.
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
PORT=${PORT:-50191}
BIN=${BIN:-./target/release}
A2R=$BIN/a2r
export MUJOCO_GL=${MUJOCO_GL:-egl}
. scripts/experiments/sweep_score.sh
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

targs=(); for t in "${INSTR[@]}"; do targs+=(--task "$t"); done
models=()
# SKIP_COMMITTED=1 leaves the committed models out of the measurements (measured before).
if [ -z "${SKIP_COMMITTED:-}" ]; then
  models+=("paper=models/adapt2reward-metaworld-paper")
  models+=("default=models/adapt2reward-metaworld")
fi
# train NAME RULE AUG EPOCHS [GRID] [VARIANTS] [DATA_DIR]: a model on the randomised scenes
# ($DATA/randomized, or DATA_DIR), AUG cached
# augmented copies, EPOCHS x STEPS steps; GRID (e.g. 4x3) adds region tokens
# (temporal.region_grid); VARIANTS (default "randomized") are the variants of $DATA/randomized
# it trains on ("randomized train" adds the training-camera episodes of TRAIN_CAMERA=M).
# All models share one frame-token cache root: the cache's directory names the image size,
# sampling rule and region grid (train/src/token_cache.rs), so their tokens never mix.
CACHE="$RUNS/cache-rand"
# wanted NAME: whether MODELS names the model (or is unset / "all").
wanted() { case " ${MODELS:-all} " in *" all "*|*" $1 "*) return 0 ;; *) return 1 ;; esac; }
# fit NAME VARIANTS DATA AUG EPOCHS A2R-TRAIN-ARGS…: `a2r train` of $RUNS/NAME (unless its
# model exists) on VARIANTS of DATA with the settings every model here shares (the instructions,
# the frame-token cache, fixed sampling, STEPS per epoch, seed 0, resumable), then adds the
# model to the measured ones.
fit() {
  local name=$1 variants=$2 data=$3 aug=$4 epochs=$5; shift 5
  local vargs=(); for v in $variants; do vargs+=(--variant "$v"); done
  local run="$RUNS/$name"
  if [ ! -f "$run/model/model.json" ]; then
    s=$SECONDS
    "$A2R" train "$@" --robot-data "$data" "${targs[@]}" "${vargs[@]}" --out "$run" \
      --cache-dir "$CACHE" --no-temporal-jitter --epochs "$epochs" --steps-per-epoch "$STEPS" \
      --seed 0 --cached-augmentations "$aug" --model-id "a2r-metaworld-$name" --resume \
      > "$run.train.log" 2>&1
    echo "trained $run in $((SECONDS - s)) s"
  fi
  models+=("$name=$run/model")
}
# SIZE (WxH, default 112x84) is the input size; `SIZE=168x112 train …` sets it for one model.
train() {
  local name=$1 rule=$2 aug=$3 epochs=$4 grid=${5:-} variants=${6:-randomized}
  local data=${7:-$DATA/randomized}
  wanted "$name" || return 0
  local w=${SIZE%x*} h=${SIZE#*x}
  local base="$RUNS/base-$SIZE-$rule${grid:+-regions$grid}"
  [ -f "$base/model.json" ] || "$A2R" init-model --out "$base" --image-width "$w" --image-height "$h" \
    --sampling "$rule" ${grid:+--region-grid "$grid"} --model-id "dinov2-s-minilm-$SIZE-untrained"
  fit "$name" "$variants" "$data" "$aug" "$epochs" --base-model "$base"
}
train rand-a2r-112x84-aug2-segment-middle segment-middle 2 8
train rand-a2r-112x84-aug0-regions segment-middle 0 4 4x3
train mix-a2r-112x84-aug2-regions segment-middle 2 8 4x3 "randomized train"
# The same with one region per patch (8x6 at 112x84): the faucet's handle covers few patches.
train mix-a2r-112x84-aug2-regions8x6 segment-middle 2 8 8x6 "randomized train"
# A larger input with one region per patch (12x8 at 168x112): as many patches per frame as the
# default's two views at 112x84 (2 x 8x6), so it costs about the same to serve, and the whole
# frame at 1.5x the resolution, where the faucet's handle and the cups are a few patches.
SIZE=168x112 train mix-a2r-168x112-aug2-regions12x8 segment-middle 2 8 12x8 "randomized train"
# Twice the randomised scenes: $DATA/randomized and a second seed's 1,600 episodes
# (`DATA=data/metaworld-extra SEED=1 scripts/experiments/collect_randomized.sh`), merged.
EXTRA=${EXTRA:-data/metaworld-extra}
if [ -d "$EXTRA/randomized" ]; then
  "$PY" scripts/experiments/merge_episodes.py --out "$DATA/randomized-2x" "$DATA/randomized" \
    "$EXTRA/randomized" | tail -n 1
  train mix2x-a2r-112x84-aug2-regions segment-middle 2 8 4x3 "randomized train" "$DATA/randomized-2x"
fi
# A diagnostic for the drawer's planner ranking: the 4x3 default's data ("randomized train")
# without region tokens ([CLS, mean patch], as the paper-protocol model) and without augmented
# copies, 300 steps: does a randomised model without region tokens rank the planner's drawer
# candidates the right way round?
train mix-a2r-112x84-aug0-cls segment-middle 0 3 "" "randomized train"
# The same at the default's budget: 2 augmented copies, 800 steps.
train mix-a2r-112x84-aug2-cls segment-middle 2 8 "" "randomized train"
# The same as the 8x6 model with the planner's candidates added (collect_planner.sh: uniform
# random actions, what a visual-MPC plan proposes, 600 episodes), merged.
PLANNER=${PLANNER:-$DATA/planner}
if [ -d "$PLANNER" ]; then
  "$PY" scripts/experiments/merge_episodes.py --out "$DATA/randomized-planner" "$DATA/randomized" \
    "$PLANNER" | tail -n 1
  train mixp-a2r-112x84-aug2-regions8x6 segment-middle 2 8 8x6 "randomized train" "$DATA/randomized-planner"
fi
# finetune NAME FROM VARIANTS EPOCHS: the trained model $RUNS/FROM fine-tuned from its own
# adapter (`--init-adapter-from-base`) on VARIANTS of $DATA/randomized, EPOCHS x STEPS steps,
# the same cache, augmented copies and seed.
finetune() {
  local name=$1 from=$2 variants=$3 epochs=$4
  wanted "$name" || return 0
  [ -f "$RUNS/$from/model/model.json" ] || [ -f "$RUNS/$name/model/model.json" ] \
    || { echo "finetune $name: train $from first" >&2; exit 1; }
  fit "$name" "$variants" "$DATA/randomized" "$AUG" "$epochs" \
    --base-model "$RUNS/$from/model" --init-adapter-from-base
}
# The 8x6 model fine-tuned on the training camera's episodes only (variant `train`, 240 per
# task), 200 steps: does the paper protocol's drawer ranking for the planner come back, and at
# what cost to the other cameras?
finetune ft86-traincam-a2r-112x84 mix-a2r-112x84-aug2-regions8x6 train 2
# The 8x6 model fine-tuned on hard examples from the planner's candidate sets
# (scripts/experiments/mine_hard.sh: the failures the 8x6 model scores highest and the successes
# it scores lowest among 32 planner proposals, in randomised training scenes), merged into its
# own data ("randomized train"), from its own adapter, EPOCHS_HARD x STEPS steps.
HARD=${HARD:-$DATA/hard}
# The model these fine-tune: the 8x6 model (mix-a2r-112x84-aug2-regions8x6 above; it was the
# committed default until the ranking fine-tune, rank-ft-a2r-112x84, replaced it).
BASE86=${BASE86:-$RUNS/mix-a2r-112x84-aug2-regions8x6/model}
MERGED=" "
# hard_ft NAME MERGED EPOCHS MERGE-FLAG A2R-TRAIN-ARGS…: NAME fine-tuned from $BASE86's adapter
# on "randomized train" of $DATA/randomized and $HARD merged into $DATA/MERGED
# (merge_episodes.py with MERGE-FLAG, e.g. --failures-only; "" for none; each merged directory
# written once per invocation), EPOCHS x STEPS steps; nothing unless $HARD exists and MODELS
# names NAME.
hard_ft() {
  local name=$1 merged=$2 epochs=$3 flag=$4; shift 4
  { [ -d "$HARD" ] && wanted "$name"; } || return 0
  if [ ! -f "$BASE86/model.json" ] && [ ! -f "$RUNS/$name/model/model.json" ]; then
    echo "$name fine-tunes $BASE86: train mix-a2r-112x84-aug2-regions8x6 first (or set BASE86)" >&2
    exit 1
  fi
  if [[ $MERGED != *" $merged "* ]]; then
    "$PY" scripts/experiments/merge_episodes.py --out "$DATA/$merged" ${flag:+"$flag" "$HARD"} \
      "$DATA/randomized" "$HARD" | tail -n 1
    MERGED+="$merged "
  fi
  fit "$name" "randomized train" "$DATA/$merged" "$AUG" "$epochs" \
    --base-model "$BASE86" --init-adapter-from-base "$@"
}
hard_ft hard-ft-a2r-112x84 randomized-hard "${EPOCHS_HARD:-3}" ""
# The same for 100 steps: how much of the ranking comes before the offline loss.
hard_ft hard-ft100-a2r-112x84 randomized-hard 1 ""
# The same with the hard failures alone (the mined successes left out), 200 steps: the hard
# successes are jittery planner proposals that happen to close the drawer.
hard_ft hardneg-ft-a2r-112x84 randomized-hardneg 2 --failures-only
# And with the hard successes alone (the mined failures left out), 200 steps.
hard_ft hardpos-ft-a2r-112x84 randomized-hardpos 2 --successes-only
# THE DEFAULT (models/adapt2reward-metaworld since 2026-12-16): the 8x6 model fine-tuned with a
# ranking loss within the mined candidate sets (RankNet: each set's successes above its
# failures, on the reward and the success probability; the mined episodes serve that loss
# alone, so the contrastive losses see exactly the 8x6 model's data), 300 steps, RANK_WEIGHT
# (default 1), 4 sets a batch.
hard_ft rank-ft-a2r-112x84 randomized-hard "${EPOCHS_HARD:-3}" "" \
  --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4
# The same at 0.3x the learning rates (lr_new 3e-5, lr_prompts 3e-4): does a gentler
# fine-tune keep the training camera's AUC?
if wanted rank-ft-lr03-a2r-112x84; then
  echo '{"lr_new": 3e-5, "lr_prompts": 3e-4}' > "$RUNS/finetune-lr03.json"
fi
hard_ft rank-ft-lr03-a2r-112x84 randomized-hard "${EPOCHS_HARD:-3}" "" \
  --config "$RUNS/finetune-lr03.json" --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4
# A second mining round (issue 9, the cups in closed loop): the default (rank-ft) fine-tuned
# again from its own adapter, with the ranking loss, on sets it mined itself ($HARD2:
# mine_hard.sh with MODEL=models/adapt2reward-metaworld ROUND=1, the cup tasks' sets widened by
# CEM groups, CEM=32 KEEP=4), EPOCHS_HARD2 (default 2) x STEPS steps.
HARD2=${HARD2:-$DATA/hard2}
if wanted rank2-ft-a2r-112x84; then
  HARD=$HARD2 BASE86=models/adapt2reward-metaworld hard_ft rank2-ft-a2r-112x84 randomized-hard2 \
    "${EPOCHS_HARD2:-2}" "" --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4
fi
# The same with the ranking loss on the success probability alone (`--ranking-scores
# success-probability`), the score the default serves since 2026-12-17: does ranking the
# served score alone keep the drawer's ranking that the averaged loss lost?
if wanted rank2sp-ft-a2r-112x84; then
  HARD=$HARD2 BASE86=models/adapt2reward-metaworld hard_ft rank2sp-ft-a2r-112x84 randomized-hard2 \
    "${EPOCHS_HARD2:-2}" "" --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4 \
    --ranking-scores success-probability
fi
# The second round on the drawer's and faucet's sets alone ($HARD2DF: mine_hard.sh with
# MODEL=<the default set to the similarity rule> ROUND=1 SETS_DRAWER=40 SETS_OTHER=16 ONLY="close_drawer
# move_faucet_handle"; the cup sets' CEM mining left out, 45 min on 2 cores), side by side:
# the averaged ranking loss (rank2df) and the success probability alone (rank2dfsp), otherwise
# the same.
HARD2DF=${HARD2DF:-$DATA/hard2-df}
if wanted rank2df-ft-a2r-112x84; then
  HARD=$HARD2DF BASE86=models/adapt2reward-metaworld hard_ft rank2df-ft-a2r-112x84 \
    randomized-hard2df "${EPOCHS_HARD2:-2}" "" --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4
fi
if wanted rank2dfsp-ft-a2r-112x84; then
  HARD=$HARD2DF BASE86=models/adapt2reward-metaworld hard_ft rank2dfsp-ft-a2r-112x84 \
    randomized-hard2df "${EPOCHS_HARD2:-2}" "" --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4 \
    --ranking-scores success-probability
fi
# Widened training cameras (issue 9, the sweep's edge cells: ±120°, -15°, -65°): the default
# fine-tuned from its own adapter on 1,600 new randomised scenes whose cameras reach 20° of
# azimuth, 10° of elevation and 0.1 m beyond the sweep's range, so that its outermost cells lie
# inside the training distribution (`DATA=data/metaworld-wide SEED=2 MARGIN=20,10,0.1
# TRAIN_CAMERA=120 scripts/experiments/collect_randomized.sh`), and the training camera's
# episodes, EPOCHS_WIDE (default 3) x STEPS steps, the offline losses alone. Beside it the
# control, in-range: the same run on the same data less the randomised episodes whose camera lies
# outside the sweep's range (`merge_episodes.py --in-sweep-range`: 787 of the 1,600, all the
# training camera's), so that what differs is the cameras beyond the range (and the number of
# distinct scenes), not the steps or the starting point. Its frame tokens are the wide run's.
WIDE=${WIDE:-data/metaworld-wide}
if [ -d "$WIDE/randomized" ]; then
  if wanted inrange-ft-a2r-112x84; then
    "$PY" scripts/experiments/merge_episodes.py --out "$WIDE/inrange" \
      --in-sweep-range "$WIDE/randomized" "$WIDE/randomized" | tail -n 1
  fi
  for pair in "wide-ft-a2r-112x84=$WIDE/randomized" "inrange-ft-a2r-112x84=$WIDE/inrange"; do
    name=${pair%%=*}; data=${pair#*=}
    wanted "$name" || continue
    fit "$name" "randomized train" "$data" "$AUG" "${EPOCHS_WIDE:-3}" \
      --base-model models/adapt2reward-metaworld --init-adapter-from-base
  done
fi
# The frame encoder's last blocks trained (issue 9: "unfreezing DINOv2's last blocks … budget it
# on the CPU"): wide-ft's run exactly (the same data, starting adapter, steps, seed and cached
# augmented copies) with the last UNFROZEN_BLOCKS (default 2) DINOv2 blocks trained too, at the
# paper's learning rate for pretrained modules (lr_pretrained, 5e-6). The cache holds the hidden
# states before those blocks (token_cache::hidden_dir), so the frozen layers run once per video
# and copy; the model directory carries its own frame_encoder.safetensors. LR_PRETRAINED=X sets
# those blocks' learning rate (model `unfrozen<N>-lrp<X>-wide-ft-a2r-112x84`, through a
# --config file), e.g. 1e-4: at 5e-6 the blocks' weights move by 3-5e-4 of their norm in 300
# steps. Same seed, so the same (video, copy) draws: a second run finds the cache warm.
if [ -d "$WIDE/randomized" ]; then
  ub=${UNFROZEN_BLOCKS:-2}
  lrp=${LR_PRETRAINED:-}
  uname="unfrozen$ub${lrp:+-lrp$lrp}-wide-ft-a2r-112x84"
  if wanted "$uname"; then
    uargs=(--train-frame-blocks "$ub")
    if [ -n "$lrp" ]; then
      echo "{\"lr_pretrained\": $lrp}" > "$RUNS/$uname.config.json"
      uargs+=(--config "$RUNS/$uname.config.json")
    fi
    fit "$uname" "randomized train" "$WIDE/randomized" "$AUG" "${EPOCHS_WIDE:-3}" \
      --base-model models/adapt2reward-metaworld --init-adapter-from-base "${uargs[@]}"
  fi
fi
# wide-ft ranks the planner's drawer candidates worse than the default (its offline losses
# undid the ranking fine-tune's work there; docs/results/issue9.md), so: the ranking fine-tune
# on top of it (rankwide-ft), on drawer and faucet candidate sets mined with wide-ft itself
# (`MODEL=runs/wide-ft-a2r-112x84/model ONLY="close_drawer move_faucet_handle"
# SETS_DRAWER=50 SETS_OTHER=20 OUT=data/metaworld/hard-wide scripts/experiments/mine_hard.sh`:
# 50 + 20 sets; the default's round had 100 drawer sets and 40 of each other task) merged into
# wide-ft's data, from wide-ft's adapter, EPOCHS_RANKWIDE (default 2) x STEPS steps.
HARDWIDE=${HARDWIDE:-$DATA/hard-wide}
if wanted rankwide-ft-a2r-112x84 && [ -d "$HARDWIDE" ]; then
  DATA=$WIDE HARD=$HARDWIDE BASE86=$RUNS/wide-ft-a2r-112x84/model hard_ft rankwide-ft-a2r-112x84 \
    randomized-hardwide "${EPOCHS_RANKWIDE:-2}" "" --ranking-loss "${RANK_WEIGHT:-1}" --ranking-sets 4
fi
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
    sweep_score "$dir" "$SWEEP" "$RUNS/sweep/$name" "$name" "$RUNS/sweep-$name" || exit 1
    tail -n 1 "$RUNS/sweep-$name.log"
  fi
done
"$PY" -m adapt2reward_sim.metaworld.sweep report --runs "$RUNS"/sweep/*/ --out "$RUNS/sweep"
