#!/usr/bin/env bash
# System packages the project needs on a fresh Debian machine (root or sudo).
#   scripts/install_system_deps.sh            engine: libusb-1.0-0 (open3d loads it at import)
#   scripts/install_system_deps.sh browser    also Chromium + ChromeDriver for the dashboard tests
set -euo pipefail
want=(libusb-1.0-0)
if [ "${1:-}" = "browser" ]; then want+=(chromium chromium-driver fonts-dejavu-core); fi
missing=()
for pkg in "${want[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
SUDO=""
[ "$(id -u)" -ne 0 ] && SUDO="sudo"
echo "installing system packages: ${missing[*]}"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
