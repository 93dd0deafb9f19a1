#!/usr/bin/env bash
# The compose stack's MetaWorld evaluation job: visual MPC with rewards from the reward service
# at $A2R_SERVER, the random row beside it, tables and plots into $RESULTS. Sizes are
# parameters (a small default that finishes in minutes; the paper's protocol is TASKS=all,
# VARIANTS="train test1 test2 test3", SEEDS="0 1 2", TRIALS=100, CANDIDATES=300).
set -euo pipefail
ADDR=${A2R_SERVER:-server:50051}
RESULTS=${RESULTS:-/results}
TASKS=${TASKS:-"close_drawer"}
VARIANTS=${VARIANTS:-"test1"}
SEEDS=${SEEDS:-"0"}
TRIALS=${TRIALS:-2}
CANDIDATES=${CANDIDATES:-8}
[ "$TASKS" = all ] && TASKS="close_drawer move_faucet_handle push_cup_away push_cup_left_to_right"
common=(--tasks $TASKS --variants $VARIANTS --seeds $SEEDS --trials "$TRIALS"
  --candidates "$CANDIDATES")
mkdir -p "$RESULTS"
echo "evaluation job: server $ADDR; tasks $TASKS; variants $VARIANTS; seeds $SEEDS;" \
  "$TRIALS trials, G = $CANDIDATES"
python -m adapt2reward_sim.metaworld.evaluate --source server --addr "$ADDR" \
  "${common[@]}" --out "$RESULTS/vmpc-server"
python -m adapt2reward_sim.metaworld.evaluate --source random "${common[@]}" \
  --out "$RESULTS/vmpc-random"
echo "results in $RESULTS: $(cd "$RESULTS" && ls -d */*.md | tr '\n' ' ')"
