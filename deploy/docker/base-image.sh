#!/usr/bin/env bash
# Build the images' base with no image registry: a Debian bookworm minbase root filesystem made
# by debootstrap from Debian's packages, with Python 3.11 and its venv module, imported into the
# local engine as $HTNLIFT_BASE_IMAGE (default htnlift-base:bookworm). About two minutes.
#   deploy/docker/base-image.sh          (make base-image; as root)
# The Debian mirror is the host's own (its apt sources), or $DEBIAN_MIRROR: none is written here.
set -euo pipefail
name=${HTNLIFT_BASE_IMAGE:-htnlift-base:bookworm}
suite=bookworm
say() { echo "base-image: $*" >&2; }

docker info >/dev/null 2>&1 || { say "no Docker engine answers (start one: dockerd --bridge=none --iptables=false --ip-masq=false)"; exit 2; }
if docker image inspect "$name" >/dev/null 2>&1 && [ -z "${REBUILD:-}" ]; then
  say "$name already exists (REBUILD=1 to make it again)"; exit 0
fi
[ "$(id -u)" = 0 ] || { say "debootstrap needs root"; exit 2; }
if ! command -v debootstrap >/dev/null; then
  say "installing Debian's debootstrap package"
  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q debootstrap
fi

mirror=${DEBIAN_MIRROR:-}
if [ -z "$mirror" ]; then
  # the first main-archive URI of the host's apt sources (deb822 or one-line format)
  mirror=$(cat /etc/apt/sources.list.d/*.sources 2>/dev/null | awk '/^URIs:/ {print $2}' | grep -v -- '-security' | head -1 || true)
  [ -n "$mirror" ] || mirror=$(grep -hE '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null \
    | grep -v -- '-security' | awk '{print $2}' | head -1 || true)
fi
[ -n "$mirror" ] || { say "no Debian mirror in the host's apt sources; set DEBIAN_MIRROR"; exit 2; }

root=$(mktemp -d /var/tmp/htnlift-rootfs.XXXXXX)
trap 'rm -rf "$root"' EXIT
say "debootstrap $suite (minbase) from the host's mirror into $root"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$suite" "$root" "$mirror" >&2
# updates as well as the release; nothing cached in the image
cat >"$root/etc/apt/sources.list" <<EOF
deb $mirror $suite main
deb $mirror $suite-updates main
EOF
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/usr/share/doc/* "$root"/usr/share/man/*
say "importing it as $name"
tar -C "$root" -c . | docker import --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' - "$name" >/dev/null
docker image ls "$name" >&2
