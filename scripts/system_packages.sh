#!/usr/bin/env bash
# Installs the Debian packages CHORUS needs when they are missing (root or sudo required only then).
# Video encoding/decoding comes with PyAV's wheels. MuJoCo renders offscreen through EGL (Mesa's
# software renderer on a CPU) or OSMesa (MUJOCO_GL=osmesa).
set -euo pipefail
PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq "${missing[@]}"
