#!/usr/bin/env bash
# One-step setup for a fresh machine; a no-op where everything already works.
#   - creates the virtual environment (.venv, or $SUGAR_VENV) and installs this package with its dev and fast
#     extras (fast = fpsample, a C++ farthest point sampling built at install: needs g++ and cmake),
#     taking the CPU build of torch where no NVIDIA driver is present;
#   - installs the system library open3d needs (libusb-1.0-0) when it is missing;
#   - checks that SAPIEN finds a render device and, only if not, installs a recent Mesa lavapipe
#     (Debian 12: from bookworm-backports), the only CPU Vulkan driver SAPIEN accepts.
# Environment: PYTHON (interpreter to build the venv from), SUGAR_VENV (venv path),
#   SUGAR_TORCH_INDEX_URL (a pip index that serves CPU torch wheels, for machines whose default index
#   only has CUDA builds), SUGAR_SETUP_FREE_GB (free disk a new install asks for, default 5).
set -euo pipefail

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${SUGAR_VENV:-$root/.venv}"
py="${PYTHON:-python3}"
say() { printf '[setup] %s\n' "$*"; }
die() { printf '[setup] ERROR: %s\n' "$*" >&2; exit 1; }

as_root() {
    if [ "$(id -u)" -eq 0 ]; then "$@"
    elif command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo "$@"
    else die "need root to run: $* (re-run as root, or install it yourself)"
    fi
}

is_debian12() { [ -r /etc/os-release ] && . /etc/os-release && [ "${ID:-}" = debian ] && [ "${VERSION_ID:-}" = 12 ]; }

apt_updated=0
apt_install() {
    command -v apt-get >/dev/null 2>&1 || die "apt-get not found: install $* with your package manager"
    if [ "$apt_updated" -eq 0 ]; then
        say "apt-get update"
        as_root apt-get update -qq || die "apt-get update failed (no network?)"
        apt_updated=1
    fi
    say "apt-get install $*"
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null \
        || die "apt-get install $* failed"
}

# A full install is about 4 GB (torch, open3d, SAPIEN, ManiSkill): refuse up front rather than let pip stop
# half-way with "No space left on device".
need_gb="${SUGAR_SETUP_FREE_GB:-5}"
check_free_space() {
    local dir="$venv" free_kb
    while [ ! -d "$dir" ]; do dir="$(dirname "$dir")"; done
    free_kb="$(df -Pk "$dir" 2>/dev/null | awk 'NR == 2 {print $4}')"
    [ -z "$free_kb" ] || [ "$free_kb" -ge $((need_gb * 1024 * 1024)) ] \
        || die "only $((free_kb / 1024)) MB free on $dir; installing needs about $need_gb GB (free some space, or set SUGAR_VENV to a folder on another disk)"
}

# --- Python environment -------------------------------------------------------------------------------
command -v "$py" >/dev/null 2>&1 || die "no Python interpreter '$py' (set PYTHON=...)"
"$py" -c 'import sys; sys.exit(not ((3, 10) <= sys.version_info[:2] <= (3, 12)))' \
    || die "Python 3.10-3.12 required, '$py' is $("$py" -V 2>&1)"
if [ ! -x "$venv/bin/python" ]; then
    check_free_space
    say "creating virtual environment $venv"
    "$py" -m venv "$venv" || die "could not create a venv (Debian: apt-get install python3-venv)"
fi
vpy="$venv/bin/python"
pip() { "$vpy" -m pip --disable-pip-version-check "$@"; }

if ! "$vpy" -c 'import torch' >/dev/null 2>&1; then
    check_free_space
    if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then
        say "NVIDIA driver found: installing torch (CUDA build)"
        pip install -q "torch>=2.1,<=2.13.0"
    else
        say "no NVIDIA driver: installing the CPU build of torch"
        if [ -n "${SUGAR_TORCH_INDEX_URL:-}" ]; then
            pip install -q torch==2.13.0 --index-url "$SUGAR_TORCH_INDEX_URL"
        else
            pip install -q torch==2.13.0
        fi
    fi
fi

stamp="$venv/.sugar-install-stamp"
want="$(cat "$root/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] || ! "$vpy" -c 'import sugar_envs' >/dev/null 2>&1; then
    say "installing sugar-bench and its dependencies into $venv"
    pip install -q -e "$root[dev,fast]" || die "pip install failed"
    echo "$want" > "$stamp"
fi

# --- system libraries -----------------------------------------------------------------------------------
if ! ldconfig -p 2>/dev/null | grep 'libusb-1.0.so.0' >/dev/null; then
    say "open3d needs libusb-1.0"
    apt_install libusb-1.0-0
fi

# --- rendering ------------------------------------------------------------------------------------------
if "$vpy" -m sugar_envs.render_device --quiet; then
    say "render device: $("$vpy" -m sugar_envs.render_device)"
else
    say "SAPIEN finds no usable render device: installing a recent Mesa lavapipe"
    is_debian12 || die "no usable Vulkan device and this is not Debian 12: install Mesa >= 24 (mesa-vulkan-drivers) or an NVIDIA driver"
    src=/etc/apt/sources.list.d/bookworm-backports.sources
    if ! grep -rqs --include='*.list' --include='*.sources' 'bookworm-backports' /etc/apt/sources.list /etc/apt/sources.list.d/; then
        # reuse the mirror and keyring of the main (non-security) Debian source
        mirror="" keyring=""
        for f in /etc/apt/sources.list.d/*.sources; do
            [ -r "$f" ] || continue
            mirror="$(grep -E '^URIs:' "$f" | grep -v security | head -n1 | awk '{print $2}')"
            keyring="$(grep -E '^Signed-By:' "$f" | head -n1 | awk '{print $2}')"
            [ -n "$mirror" ] && break
        done
        if [ -z "$mirror" ] && [ -r /etc/apt/sources.list ]; then
            mirror="$(grep -E '^deb ' /etc/apt/sources.list | grep -v security | head -n1 \
                | sed -E 's/^deb +(\[[^]]*\] +)?//' | awk '{print $1}')"
        fi
        [ -n "$mirror" ] || die "cannot find the Debian mirror in /etc/apt/sources*"
        say "adding bookworm-backports from $mirror"
        {
            printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\n' "$mirror"
            [ -n "$keyring" ] && printf 'Signed-By: %s\n' "$keyring"
        } | as_root tee "$src" >/dev/null
        apt_updated=0
    fi
    apt_install -t bookworm-backports mesa-vulkan-drivers libvulkan1
    "$vpy" -m sugar_envs.render_device --quiet \
        || die "SAPIEN still finds no render device after installing lavapipe; run: $vpy -m sugar_envs.render_device"
    say "render device: $("$vpy" -m sugar_envs.render_device)"
fi
say "ready: $venv"
