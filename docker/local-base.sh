#!/usr/bin/env bash
# Make a Debian bookworm base image locally, for machines that reach deb.debian.org but no container registry.
#
#   docker/local-base.sh [IMAGE]          (default scalablemap-base:bookworm; needs root, debootstrap, docker)
#
# The image stands in for `python:3.11-slim-bookworm` in docker/Dockerfile.cpu / Dockerfile.cuda (build arg
# BASE_IMAGE) and is the base of docker/Dockerfile.nginx. Contents: debootstrap's minbase variant plus python3
# (3.11, Debian's), python3-venv, python-is-python3 (so `python` works, as in the official image) and
# ca-certificates, upgraded from bookworm-updates and bookworm-security, without apt lists or caches.
# Differences from the official image that matter to the Dockerfiles: the interpreter is /usr/bin/python3.11,
# not /usr/local/bin/python3.11; both stages of a build use the same base, so the copied venv finds it.
#
# Certificates: the host's locally added CA certificates (Debian's /usr/local/share/ca-certificates/*.crt, e.g.
# the CA of a TLS-inspecting egress proxy) are added to the image's trust store, so that pip inside a build
# reaches the package index the way the host does; PIP_CERT points pip at that store. Only certificates are
# copied (*.crt), and the image label lists them. SCALABLEMAP_BASE_CA_CERTS="" adds none; a space-separated list
# of .crt files replaces the default.
#
# Skips the work when IMAGE already exists (SCALABLEMAP_BASE_REBUILD=1 forces a rebuild).
# Environment: DEBIAN_MIRROR (default http://deb.debian.org/debian), DEBIAN_SECURITY_MIRROR
# (default http://deb.debian.org/debian-security), SCALABLEMAP_BASE_TIMEOUT_S (default 1200).
set -euo pipefail

IMAGE=${1:-scalablemap-base:bookworm}
SUITE=bookworm
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
SECURITY_MIRROR=${DEBIAN_SECURITY_MIRROR:-http://deb.debian.org/debian-security}
LIMIT=${SCALABLEMAP_BASE_TIMEOUT_S:-1200}
PACKAGES=python3,python3-venv,python-is-python3,ca-certificates

log() { printf '[local-base] %s\n' "$*" >&2; }

if [[ ${SCALABLEMAP_BASE_REBUILD:-0} != 1 ]] && docker image inspect "$IMAGE" >/dev/null 2>&1; then
    log "$IMAGE exists; nothing to do (SCALABLEMAP_BASE_REBUILD=1 rebuilds it)"
    exit 0
fi
if [[ $(id -u) != 0 ]]; then
    log "debootstrap needs root"; exit 1
fi
command -v debootstrap >/dev/null || { log "debootstrap is not installed (apt-get install debootstrap)"; exit 1; }

ROOTFS=$(mktemp -d /var/tmp/scalablemap-base.XXXXXX)
chmod 0755 "$ROOTFS"   # becomes the image's `/`: mktemp's 0700 would lock every non-root user out
cleanup() {
    # debootstrap may leave /proc or /sys mounted inside the tree when it is interrupted
    for m in proc sys dev/pts; do
        mountpoint -q "$ROOTFS/$m" 2>/dev/null && umount -l "$ROOTFS/$m" || true
    done
    rm -rf --one-file-system "$ROOTFS" "$ROOTFS.log"
}
trap cleanup EXIT

t0=$(date +%s)
log "debootstrap $SUITE (minbase + $PACKAGES) from $MIRROR into $ROOTFS"
timeout "$LIMIT" debootstrap --variant=minbase --include="$PACKAGES" "$SUITE" "$ROOTFS" "$MIRROR" \
    > "$ROOTFS.log" 2>&1 || { tail -n 40 "$ROOTFS.log" >&2; rm -f "$ROOTFS.log"; exit 1; }
rm -f "$ROOTFS.log"

cat > "$ROOTFS/etc/apt/sources.list" <<EOF
deb $MIRROR $SUITE main
deb $MIRROR $SUITE-updates main
deb $SECURITY_MIRROR $SUITE-security main
EOF
# Same policy as the official Debian images: no recommends, no docs/man pages from later installs.
cat > "$ROOTFS/etc/apt/apt.conf.d/90scalablemap" <<'EOF'
APT::Install-Recommends "false";
APT::Install-Suggests "false";
EOF
cat > "$ROOTFS/etc/dpkg/dpkg.cfg.d/90scalablemap-nodoc" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
EOF
if [[ -n ${SCALABLEMAP_BASE_CA_CERTS+set} ]]; then
    read -r -a EXTRA_CA <<<"$SCALABLEMAP_BASE_CA_CERTS"
else
    shopt -s nullglob; EXTRA_CA=(/usr/local/share/ca-certificates/*.crt); shopt -u nullglob
fi
CA_NAMES=
for crt in "${EXTRA_CA[@]}"; do
    [[ $crt == *.crt && -f $crt ]] || { log "not a .crt file: $crt"; exit 1; }
    install -m 0644 "$crt" "$ROOTFS/usr/local/share/ca-certificates/$(basename "$crt")"
    CA_NAMES+="${CA_NAMES:+ }$(basename "$crt")"
done
[[ -n $CA_NAMES ]] && log "adding the host's CA certificates: $CA_NAMES"
log "applying bookworm-updates and bookworm-security"
cp /etc/resolv.conf "$ROOTFS/etc/resolv.conf"
timeout "$LIMIT" chroot "$ROOTFS" /bin/sh -c \
    'export DEBIAN_FRONTEND=noninteractive; apt-get -q update && apt-get -q -y upgrade && apt-get clean && update-ca-certificates' \
    > "$ROOTFS.log" 2>&1 || { tail -n 40 "$ROOTFS.log" >&2; rm -f "$ROOTFS.log"; exit 1; }
rm -f "$ROOTFS.log"
rm -rf "$ROOTFS"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/*.bin "$ROOTFS"/var/log/*.log \
       "$ROOTFS"/usr/share/doc/*/changelog* "$ROOTFS"/usr/share/man/*
: > "$ROOTFS/etc/resolv.conf"   # docker mounts its own at run time
python_version=$(chroot "$ROOTFS" python --version 2>&1)

log "docker import -> $IMAGE ($python_version)"
tar --numeric-owner -C "$ROOTFS" -c . | docker import \
    --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
    --change "LABEL org.scalablemap.extra-ca-certificates=\"${CA_NAMES:-none}\"" \
    --change 'CMD ["/bin/bash"]' \
    --change "LABEL org.opencontainers.image.description=\"Debian $SUITE minbase via debootstrap, $python_version\"" \
    - "$IMAGE" >/dev/null
log "done in $(( $(date +%s) - t0 )) s: $(docker image inspect -f '{{.Size}}' "$IMAGE") bytes"
