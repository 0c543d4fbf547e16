#!/usr/bin/env bash
# Installs the Debian packages CHORUS needs when they are missing (root or sudo required only then).
# Video encoding/decoding comes with PyAV's wheels, so the data layer needs no system package.
set -euo pipefail
# Add a package here when a component starts to need one (the simulator will need libosmesa6).
PACKAGES=()
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}"
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq "${missing[@]}"
