#!/usr/bin/env bash
# Print a base image for the slr Dockerfile: python:3.11-slim when it is here or can be pulled,
# else a Debian bookworm (Python 3.11) image built with debootstrap and `docker import`, for
# machines that reach Debian's mirror but no image registry. Builds are noted in $state/created.
set -euo pipefail
state=${SLR_COMPOSE_STATE:-build/compose}
official=${SLR_BASE_IMAGE:-python:3.11-slim}
local_tag=slr-base:bookworm-python3.11
mkdir -p "$state"

if docker image inspect "$official" >/dev/null 2>&1; then
  echo "$official"
  exit 0
fi
if timeout "${SLR_PULL_TIMEOUT_S:-120}" docker pull -q "$official" >/dev/null 2>"$state/pull.log"; then
  echo "image $official" >>"$state/created"
  echo "$official"
  exit 0
fi
echo "base-image.sh: docker pull $official failed: $(tail -n 1 "$state/pull.log")" >&2
if docker image inspect "$local_tag" >/dev/null 2>&1; then
  echo "$local_tag"
  exit 0
fi
echo "base-image.sh: building $local_tag with debootstrap instead" >&2
command -v debootstrap >/dev/null 2>&1 || {
  [ "$(id -u)" = 0 ] || { echo "base-image.sh: debootstrap needs root" >&2; exit 2; }
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
}
rootfs=$state/rootfs
rm -rf "$rootfs"
trap 'rm -rf "$rootfs"' EXIT  # root-owned and ~300 MB: never left behind
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  bookworm "$rootfs" "${SLR_DEBIAN_MIRROR:-http://deb.debian.org/debian}" >"$state/debootstrap.log" 2>&1 \
  || { tail -n 20 "$state/debootstrap.log" >&2; exit 1; }
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/*
tar -C "$rootfs" -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["python3"]' - "$local_tag" >/dev/null
echo "image $local_tag" >>"$state/created"
echo "$local_tag"
