#!/bin/sh
# Installs the Debian packages bonecap needs to build and test, when missing.
# Idempotent: does nothing when every package is present. Not root: prints
# the exact command to run instead and fails.
set -eu

PKGS="build-essential pkg-config libjansson-dev liblapacke-dev libopenblas-dev \
libcmocka-dev libexpat1-dev libuv1-dev libwslay-dev libhttp-parser-dev libssl-dev clang-format \
libnifti2-dev libpng-dev zlib1g-dev dcm2niix libsimbody-dev"

missing=""
for p in $PKGS; do
    if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed"; then
        missing="$missing $p"
    fi
done

[ -z "$missing" ] && exit 0

cmd="apt-get install -y --no-install-recommends$missing"
if [ "$(id -u)" -ne 0 ]; then
    echo "deps.sh: missing packages:$missing" >&2
    echo "deps.sh: run as root: apt-get update && $cmd" >&2
    exit 1
fi
echo "deps.sh: installing$missing" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >&2
$cmd >&2
