#!/usr/bin/env bash
# System libraries the project needs from Debian: OSMesa for pyrender's headless backend.
# Idempotent: installs only what is missing, so a machine that has them makes no network call.
set -euo pipefail
missing=()
for pkg in libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "hullforge needs Debian packages: ${missing[*]} (run: sudo apt-get install ${missing[*]})" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
