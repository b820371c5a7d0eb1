#!/usr/bin/env bash
# The system libraries the build links: OpenBLAS (LAPACK for Clarabel's PSD cone, used by
# the algebraic-connectivity designer) and the libgfortran.so link that lapack-sys asks
# for. Installs them with apt-get when they are missing (Debian/Ubuntu); elsewhere, install
# OpenBLAS with LAPACK and a gfortran runtime with the system's package manager.
set -euo pipefail
packages=(libopenblas-dev libgfortran-12-dev pkg-config)
missing=()
for p in "${packages[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
    exit 0
fi
sudo=""
if [ "$(id -u)" -ne 0 ]; then
    sudo="sudo"
fi
echo "installing ${missing[*]}" >&2
$sudo apt-get install -y --no-install-recommends "${missing[@]}" >&2 \
    || { $sudo apt-get update >&2 && $sudo apt-get install -y --no-install-recommends "${missing[@]}" >&2; }
