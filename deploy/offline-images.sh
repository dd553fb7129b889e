#!/usr/bin/env bash
# Builds every image deploy/compose.replicas.yaml needs, with podman and no container registry
# (only a Debian mirror and PyPI are reached), then:
#
#   deploy/offline-images.sh
#   podman-compose -f deploy/compose.replicas.yaml -f deploy/compose.offline.yaml up -d
#
# 1. a Debian bookworm base: debootstrap --variant=minbase, imported with `podman import`; the
#    tarball is cached outside the repository ($LCD_OFFLINE_CACHE, default ~/.cache/lcd-offline),
#    so a fresh clone on the same machine skips the debootstrap;
# 2. on it, a Python 3.11 image (deploy/offline/python.Containerfile) and the service image from
#    docker/Dockerfile with that as its BASE;
# 3. stand-ins for postgres:15 and nginx:1.27-alpine from Debian's packages (deploy/offline/).
# The tags are the images deploy/compose.offline.yaml names (tests/test_deploy.py checks them).
# podman's layer cache makes a second run take seconds. Needs root (debootstrap), podman and
# debootstrap: apt-get install podman runc debootstrap.
#
# LCD_DEBIAN_MIRROR   the Debian mirror (default http://deb.debian.org/debian)
# LCD_OFFLINE_CACHE   where the base tarball and the build's pip.conf are kept
# CONTAINERS_CONF     podman's configuration; unset, and podman cannot run a container with its
#                     own, deploy/offline/containers.conf is used (and the script says so)
set -euo pipefail
cd "$(dirname "$0")/.."

mirror=${LCD_DEBIAN_MIRROR:-http://deb.debian.org/debian}
cache=${LCD_OFFLINE_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/lcd-offline}
suite=bookworm
# bump when the base recipe below changes: a cached tarball or image of another recipe is not reused
recipe=r1
base=localhost/lcd-offline/debian:$suite-$recipe
python_image=localhost/lcd-offline/python:3.11
postgres_image=localhost/lcd-offline/postgres:15
nginx_image=localhost/lcd-offline/nginx:bookworm
service_image=localhost/lcd-service:latest
builder_image=localhost/lcd-offline/service-builder:latest
mkdir -p "$cache"

# exit status 3: this machine cannot do it at all (tests/test_compose_stack.py skips on it, saying why)
cannot() { echo "offline-images.sh: $*" >&2; exit 3; }
command -v podman >/dev/null || cannot "podman is not installed (apt-get install podman runc)"
podman info >/dev/null 2>&1 || cannot "podman does not start here: $(podman info 2>&1 | tail -1)"

step() { printf '\n== %s (%ss)\n' "$*" "$SECONDS"; }

# --- 1. the Debian base -------------------------------------------------------------------
tarball=$cache/debian-$suite-minbase-$recipe.tar
if podman image exists "$base"; then
    step "base $base: present"
else
    if [ ! -s "$tarball" ]; then
        command -v debootstrap >/dev/null || cannot "debootstrap is not installed and $tarball is not cached"
        [ "$(id -u)" = 0 ] || cannot "debootstrap needs root and $tarball is not cached"
        step "debootstrap $suite from $mirror"
        rootfs=$(mktemp -d "$cache/rootfs.XXXXXX")
        trap 'rm -rf "$rootfs"' EXIT
        debootstrap --variant=minbase "$suite" "$rootfs" "$mirror" >"$cache/debootstrap.log" \
            || { tail -20 "$cache/debootstrap.log"; exit 1; }
        cat >"$rootfs/etc/apt/sources.list" <<EOF
deb $mirror $suite main
deb $mirror $suite-updates main
deb ${mirror%/debian}/debian-security $suite-security main
EOF
        # as Docker's Debian images: services never start while a package installs (nginx's would),
        # and no apt lists or downloaded packages are left in a layer
        printf '#!/bin/sh\nexit 101\n' >"$rootfs/usr/sbin/policy-rc.d"
        chmod 755 "$rootfs/usr/sbin/policy-rc.d"
        printf '%s\n' 'APT::Keep-Downloaded-Packages "false";' 'Dir::Cache::pkgcache "";' 'Dir::Cache::srcpkgcache "";' \
            >"$rootfs/etc/apt/apt.conf.d/docker-clean"
        # documentation, manual pages and translations are not needed in a container
        cat >"$rootfs/etc/dpkg/dpkg.cfg.d/docker-excludes" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/info/*
path-exclude /usr/share/locale/*
EOF
        rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/*.bin "$rootfs"/var/cache/apt/archives/*.deb \
            "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/*
        tar -C "$rootfs" --numeric-owner -cf "$tarball.part" .
        mv "$tarball.part" "$tarball"
        rm -rf "$rootfs"
        trap - EXIT
    fi
    step "import $tarball as $base"
    podman import --change 'CMD ["/bin/bash"]' "$tarball" "$base" >/dev/null
fi

# podman's defaults fail in some container sandboxes (see deploy/offline/containers.conf)
if [ -z "${CONTAINERS_CONF:-}" ] && ! podman run --rm "$base" true >/dev/null 2>&1; then
    export CONTAINERS_CONF=$PWD/deploy/offline/containers.conf
    echo "podman cannot run a container with its own configuration here: using CONTAINERS_CONF=$CONTAINERS_CONF"
    echo "(export the same before podman-compose)"
fi
podman run --rm "$base" true || cannot "podman cannot run a container on this machine"

# --- 2. Python and the service image -------------------------------------------------------
# pip inside the build trusts what this host trusts (a TLS-inspecting proxy's CA, say) and uses
# this host's index when it is a URL; both are mounted for the build only, never in a layer.
pip_conf=$cache/pip.conf
printf '[global]\n' >"$pip_conf"
mounts=(-v "$pip_conf:/etc/pip.conf:ro")
if [ -f /etc/ssl/certs/ca-certificates.crt ]; then
    printf 'cert = /etc/ssl/certs/ca-certificates.crt\n' >>"$pip_conf"
    mounts+=(-v /etc/ssl/certs:/etc/ssl/certs:ro)
fi
index=${PIP_INDEX_URL:-$( (pip config get global.index-url || python3 -m pip config get global.index-url) 2>/dev/null || true)}
case $index in http://* | https://*) printf 'index-url = %s\n' "$index" >>"$pip_conf" ;; esac

# --format docker: the OCI format drops HEALTHCHECK. The label marks what this script built (and
# what is built on it), so the prune at the end takes only images of this lineage
label=io.lcd.offline-images=1
build() { podman build --format docker --layers --label "$label" "$@"; }

step "build $python_image"
build --build-arg BASE="$base" -t "$python_image" -f deploy/offline/python.Containerfile deploy/offline
step "build $service_image from docker/Dockerfile"
service=(--build-arg BASE="$python_image" "${mounts[@]}" --ignorefile docker/Dockerfile.dockerignore -f docker/Dockerfile)
# the builder stage gets a tag of its own: untagged, the prune at the end would take its cached layers
build "${service[@]}" --target builder -t "$builder_image" .
build "${service[@]}" -t "$service_image" .

# --- 3. the PostgreSQL and nginx stand-ins -------------------------------------------------
step "build $postgres_image"
build --build-arg BASE="$base" -t "$postgres_image" -f deploy/offline/postgres.Containerfile deploy/offline
step "build $nginx_image"
build --build-arg BASE="$base" -t "$nginx_image" -f deploy/offline/nginx.Containerfile deploy/offline

# the images (and their cached layers) that this run's builds replaced: a new commit's sources
# would otherwise leave a virtualenv's worth (600 MB) behind on every run
podman image prune -f --filter "label=$label" >/dev/null
step "done"
podman images --format '{{.Repository}}:{{.Tag}} {{.Size}}' \
    | grep -E "^($base|$python_image|$postgres_image|$nginx_image|$service_image) "
