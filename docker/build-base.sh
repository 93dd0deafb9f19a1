#!/usr/bin/env bash
# The local base image for machines without a container registry: a minimal Debian root made by
# debootstrap from Debian's package mirror and `docker import`ed as $A2R_BASE (default
# a2r-debian:bookworm). Users with a registry skip this and build on the public image instead
# (`A2R_BASE=debian:bookworm-slim docker/build.sh`). The root also gets this machine's extra CA
# certificates (/usr/local/share/ca-certificates, e.g. a TLS-intercepting proxy's), so apt and
# pip inside image builds trust what the host trusts. Idempotent: an existing tag is kept
# (FORCE=1 rebuilds it).
set -euo pipefail
TAG=${A2R_BASE:-a2r-debian:bookworm}
SUITE=${SUITE:-bookworm}
MIRROR=${MIRROR:-http://deb.debian.org/debian}
if docker image inspect "$TAG" >/dev/null 2>&1 && [ -z "${FORCE:-}" ]; then
  echo "base $TAG exists"
  exit 0
fi
if ! command -v debootstrap >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get install -y -qq debootstrap >/dev/null
  else
    echo "debootstrap is required (apt-get install debootstrap) to build $TAG" >&2
    exit 1
  fi
fi
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
echo "debootstrap $SUITE from $MIRROR (about a minute)"
debootstrap --variant=minbase --include=ca-certificates "$SUITE" "$root" "$MIRROR" >/dev/null
cat > "$root/etc/apt/sources.list" <<SOURCES
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
SOURCES
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
  cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
  chroot "$root" update-ca-certificates >/dev/null
fi
chroot "$root" apt-get clean
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin
tar -C "$root" -c . | docker import --change 'CMD ["/bin/bash"]' - "$TAG" >/dev/null
echo "built base $TAG"
