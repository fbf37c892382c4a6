#!/usr/bin/env bash
# Installs the Debian packages facemorph needs, only those missing (idempotent).
#   libusb-1.0-0                     open3d needs it just to import
#   libvulkan1 mesa-vulkan-drivers   software rendering (Filament on llvmpipe) for Open3D
#   xvfb                             the app tests run the Open3D window under a virtual display
#   nodejs npm (only without a node)  the Khronos glTF-Validator for the export tests
#   chromium                         three.js plays the exported GLB in a real (headless) browser
set -euo pipefail
packages=(libusb-1.0-0 libvulkan1 mesa-vulkan-drivers xvfb chromium)
command -v node >/dev/null 2>&1 && command -v npm >/dev/null 2>&1 || packages+=(nodejs npm)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}" >&2
if [ "$(id -u)" -eq 0 ]; then sudo=(); else sudo=(sudo); fi
export DEBIAN_FRONTEND=noninteractive
"${sudo[@]}" apt-get update -qq
"${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
