#!/bin/bash
# A local base image for docker/Dockerfile where no image registry can be pulled from:
# Debian bookworm (minbase) with python3 3.11, venv, pip and gcc, made from Debian's packages by debootstrap.
#
#   docker/base-image.sh [NAME]        # NAME defaults to edmpc-base:bookworm; needs root, debootstrap, docker
#
# Does nothing when the image exists already (remove it with `docker image rm NAME` to make it again).
# Then: docker build -f docker/Dockerfile --build-arg BASE_IMAGE=NAME -t edmpc-sil .
set -euo pipefail

name=${1:-edmpc-base:bookworm}
mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}

if docker image inspect "$name" >/dev/null 2>&1; then
    echo "base-image: $name exists"
    exit 0
fi
for tool in debootstrap docker tar; do
    command -v "$tool" >/dev/null || { echo "base-image: $tool not found (apt-get install $tool)" >&2; exit 2; }
done

root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
echo "base-image: debootstrap bookworm into $root (a few minutes)"
debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,libstdc++6,gcc,libc6-dev,ca-certificates \
    bookworm "$root" "$mirror" >"$root.log" 2>&1 || { tail -20 "$root.log" >&2; exit 1; }
rm -f "$root.log"
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
# an imported image has no environment: PATH as Debian's login shells have it
tar -C "$root" -c . | docker import \
    -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' -c 'CMD ["/bin/bash"]' - "$name"
echo "base-image: $name made"
