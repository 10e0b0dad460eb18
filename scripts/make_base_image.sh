#!/usr/bin/env bash
# Build a local Debian 12 base image with debootstrap, for a Docker engine that cannot pull from Docker Hub.
#
#   sudo scripts/make_base_image.sh [TAG]        # default tag: privswarm-base:bookworm
#   docker build --build-arg BASE_IMAGE=privswarm-base:bookworm ...   (scripts/compose_check.sh --base-image TAG)
#
# Needs root, debootstrap (apt-get install debootstrap) and Debian's package mirror. The image is Debian's
# minbase variant with the documentation, man pages and locales left out as debian:bookworm-slim does; the
# Dockerfile installs Python 3.11 from Debian on top of it, as it does on debian:bookworm-slim.
set -euo pipefail

TAG="${1:-privswarm-base:bookworm}"
MIRROR="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
command -v debootstrap >/dev/null || { echo "debootstrap is not installed (apt-get install debootstrap)" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "debootstrap needs root" >&2; exit 2; }

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
root="$work/rootfs"
debootstrap --variant=minbase bookworm "$root" "$MIRROR" >"$work/debootstrap.log" 2>&1 \
    || { tail -20 "$work/debootstrap.log" >&2; exit 1; }

# As debian:bookworm-slim: no docs, man pages or locales from later installs, no apt caches.
cat >"$root/etc/dpkg/dpkg.cfg.d/docker-slim" <<'CFG'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
path-include /usr/share/locale/locale.alias
CFG
cat >"$root/etc/apt/apt.conf.d/docker-clean" <<'CFG'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/*.bin || true"; };
APT::Install-Recommends "false";
CFG
find "$root/usr/share/doc" -mindepth 1 -not -name copyright -not -type d -delete 2>/dev/null || true
rm -rf "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/var/cache/apt/archives/*.deb \
    "$root"/var/cache/apt/*.bin "$root"/var/lib/apt/lists/* "$root"/var/log/*.log
find "$root/usr/share/locale" -mindepth 1 -maxdepth 1 -not -name locale.alias -exec rm -rf {} + 2>/dev/null || true

tar --numeric-owner -C "$root" -c . | docker import --change 'CMD ["/bin/bash"]' - "$TAG" >/dev/null
docker image ls "$TAG" --format '{{.Repository}}:{{.Tag}} {{.Size}}'
