# Sourced by robust.sh and joint.sh: sweep_score MODEL_DIR SWEEP_DATA OUT LABEL LOG serves
# MODEL_DIR with "$BIN/a2r-server" on 127.0.0.1:$PORT, scores the camera sweep's episodes in
# SWEEP_DATA with it into OUT (`adapt2reward_sim.metaworld.sweep score`, which waits for the
# server), and stops the server; LOG.server.log and LOG.log keep their output. On failure it
# prints the score log's tail and returns 1.
sweep_score() {
  local dir=$1 data=$2 out=$3 label=$4 log=$5 pid
  A2R_METRICS_ADDR=off "$BIN/a2r-server" --addr "127.0.0.1:$PORT" --model-dir "$dir" \
    > "$log.server.log" 2>&1 &
  pid=$!
  if ! "$PY" -m adapt2reward_sim.metaworld.sweep score --data "$data" --addr "127.0.0.1:$PORT" \
      --out "$out" --label "$label" > "$log.log" 2>&1; then
    kill "$pid"; wait "$pid" || true; tail -5 "$log.log"; return 1
  fi
  kill "$pid"; wait "$pid" || true
}
