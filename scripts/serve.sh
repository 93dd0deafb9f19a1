#!/usr/bin/env bash
# Set up and serve the default model: build, fetch the pinned backbones (idempotent), serve the
# committed trained model (models/adapt2reward-metaworld: manifest + adapter, backbones found in
# $A2R_HOME/backbones by hash). A2R_MODEL_DIR serves another model directory instead. Extra
# arguments go to a2r-server.
set -euo pipefail
cd "$(dirname "$0")/.."
# oneDNN for the bf16 frame encoder (the server serves f32, with a warning, without it).
if ! ldconfig -p | grep -q 'libdnnl.so.2' && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  apt-get update -qq && apt-get install -y -qq libdnnl2 >/dev/null || true
fi
# oneDNN 3.x where the test setup installed it (pip: onednn-cpu-gomp), a few percent faster.
if [ -z "${A2R_DNNL_LIBRARY:-}" ] && [ -f .venv/lib/libdnnl.so.3 ]; then
  export A2R_DNNL_LIBRARY="$PWD/.venv/lib/libdnnl.so.3"
fi
cargo build --release -p a2r-cli -p a2r-server -p a2r-client --bins
./target/release/a2r fetch-backbones ${A2R_PIP:+--pip "$A2R_PIP"}
exec ./target/release/a2r-server --model-dir "${A2R_MODEL_DIR:-models/adapt2reward-metaworld}" "$@"
