#!/usr/bin/env bash
# Builds the images from this checkout: a2r-server, a2r-model and a2r-sim (tag $A2R_TAG,
# default latest). The base is $A2R_BASE: by default the local a2r-debian:bookworm, made by
# docker/build-base.sh when missing (no registry needed); set A2R_BASE=debian:bookworm-slim to
# build on the public image. The server binaries come from `cargo build --release` on this
# machine (built here if missing), staged with the default model and the backbones (fetched and
# checked by hash with `a2r fetch-backbones`) so the images copy them in seconds.
#   IMAGES="server model" docker/build.sh     # only some images
set -euo pipefail
cd "$(dirname "$0")/.."
BASE=${A2R_BASE:-a2r-debian:bookworm}
TAG=${A2R_TAG:-latest}
IMAGES=${IMAGES:-"server model sim"}
MODEL=${A2R_MODEL:-models/adapt2reward-metaworld}
[ "$BASE" = a2r-debian:bookworm ] && A2R_BASE=$BASE docker/build-base.sh
if [ ! -x target/release/a2r-server ] || [ ! -x target/release/a2r-client ] || [ ! -x target/release/a2r ]; then
  cargo build --release -p a2r-cli -p a2r-server -p a2r-client --bins
fi
PY=${PY:-python3}
[ -x .venv/bin/python ] && PY=.venv/bin/python
backbones=${A2R_BACKBONES:-${A2R_HOME:-${XDG_CACHE_HOME:-$HOME/.cache}/adapt2reward}/backbones}
./target/release/a2r fetch-backbones --dir "$backbones" --pip "$PY -m pip" >/dev/null
stage=docker/stage
rm -rf "$stage"
mkdir -p "$stage/bin" "$stage/models/backbones"
# Copies, world-readable: the images run as a non-root user.
cp target/release/a2r-server target/release/a2r-client "$stage/bin/"
cp -r "$MODEL" "$stage/models/"
for f in backbones.json dinov2-small.safetensors minilm-l6.safetensors minilm-l6-tokenizer.json minilm-l6-config.json; do
  cp "$backbones/$f" "$stage/models/backbones/"
done
chmod -R a+rX,go-w "$stage"
for image in $IMAGES; do
  s=$SECONDS
  docker build -q --build-arg "BASE=$BASE" -f "docker/$image.Dockerfile" -t "a2r-$image:$TAG" . >/dev/null
  echo "built a2r-$image:$TAG ($((SECONDS - s)) s)"
done
