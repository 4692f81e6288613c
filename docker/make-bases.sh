#!/usr/bin/env bash
# Build the images' base locally, for hosts that reach Debian's package mirror but no container
# registry (so `python:3.11-slim` and `pytorch/pytorch` cannot be pulled). Users with a registry
# need none of this: `docker compose build` pulls the usual bases.
#
#   sudo docker/make-bases.sh                      # imports hinted-networks/base:bookworm
#   HINTED_GENERATOR_BASE=hinted-networks/base:bookworm \
#   HINTED_TRAINER_BASE=hinted-networks/base:bookworm HINTED_TRAINER_TORCH=cpu docker compose build
#
# The base is a minimal Debian bookworm root (debootstrap) with Python 3.11, venv and the CA
# certificates, plus this host's own local CA certificates (those `update-ca-certificates` adds
# from /usr/local/share/ca-certificates), so that pip inside a build trusts a proxy that the host
# trusts. Needs root, debootstrap and a running Docker engine (DOCKER_HOST is honoured).
set -euo pipefail

TAG=${1:-hinted-networks/base:bookworm}
SUITE=${HINTED_BASE_SUITE:-bookworm}
MIRROR=${HINTED_BASE_MIRROR:-http://deb.debian.org/debian}

if [ "$(id -u)" != 0 ]; then
    echo "make-bases.sh: debootstrap needs root; run it with sudo" >&2
    exit 2
fi
if ! command -v debootstrap >/dev/null; then
    echo "make-bases.sh: debootstrap is missing; install it (apt-get install debootstrap)" >&2
    exit 2
fi
if ! docker info >/dev/null 2>&1; then
    echo "make-bases.sh: no Docker engine answers (DOCKER_HOST=${DOCKER_HOST:-default}); start one first" >&2
    exit 2
fi

root=$(mktemp -d "${TMPDIR:-/tmp}/hinted-base.XXXXXX")
cleanup() {
    # a failed debootstrap can leave /proc and /sys mounted inside the root
    umount -l "$root/proc" "$root/sys" 2>/dev/null || true
    rm -rf --one-file-system "$root"
}
trap cleanup EXIT

echo "make-bases.sh: debootstrap $SUITE into $root (a few minutes)"
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
    "$SUITE" "$root" "$MIRROR" >"$root.log" 2>&1 || {
    echo "make-bases.sh: debootstrap failed; the last lines of its log ($root.log):" >&2
    tail -20 "$root.log" >&2
    exit 1
}
rm -f "$root.log"

shopt -s nullglob
local_cas=(/usr/local/share/ca-certificates/*.crt)
if [ ${#local_cas[@]} -gt 0 ]; then
    cp "${local_cas[@]}" "$root/usr/local/share/ca-certificates/"
    chroot "$root" update-ca-certificates >/dev/null
fi
# a smaller image: no package lists, caches or documentation
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/* "$root"/usr/share/doc/* "$root"/usr/share/man/*

# pip uses its own CA bundle unless told otherwise: point it at the system's (with the host's CAs)
tar -C "$root" -c . | docker import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
    --change 'ENV REQUESTS_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt' \
    --change 'CMD ["/bin/bash"]' \
    - "$TAG" >/dev/null
echo "make-bases.sh: imported $TAG"
