#!/usr/bin/env bash
# Vendors the dashboard's browser libraries and the API docs page's Swagger UI (pinned in
# package.json + package-lock.json) from the npm registry into services/api/static/vendor/, with
# their licenses: the service runs on a shop-floor network with no internet, so nothing is loaded
# from a CDN.
#   scripts/vendor_static.sh          install when package-lock.json changed (else no-op, fast)
#   scripts/vendor_static.sh --force  install again
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
dest="$root/services/api/static/vendor"
stamp="$dest/.lock-sha256"
want="$(sha256sum "$root/package-lock.json" | cut -d' ' -f1)"
if [ "${1:-}" != "--force" ] && [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] \
  && [ -f "$dest/three/three.module.js" ] && [ -f "$dest/three/addons/controls/OrbitControls.js" ] \
  && [ -f "$dest/swagger-ui/swagger-ui-bundle.js" ]; then
  exit 0
fi
command -v npm >/dev/null || { echo "vendor_static.sh: npm is required (apt-get install npm)" >&2; exit 2; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cp "$root/package.json" "$root/package-lock.json" "$work/"
# --ignore-scripts: no install script of a dependency runs on the build machine.
(cd "$work" && npm ci --ignore-scripts --no-audit --no-fund --loglevel=error >/dev/null)
three="$work/node_modules/three"
staging="$work/vendor"
mkdir -p "$staging/three/addons/controls"
cp "$three/build/three.module.js" "$three/build/three.core.js" "$staging/three/"
cp "$three/examples/jsm/controls/OrbitControls.js" "$staging/three/addons/controls/"
cp "$three/LICENSE" "$staging/three/LICENSE"
swagger="$work/node_modules/swagger-ui-dist"
mkdir -p "$staging/swagger-ui"
cp "$swagger/swagger-ui-bundle.js" "$swagger/swagger-ui.css" "$swagger/favicon-32x32.png" \
  "$swagger/LICENSE" "$staging/swagger-ui/"
for package in "$three" "$swagger"; do
  node -e 'const p=require(process.argv[1]);console.log(p.name+"@"+p.version+" "+p.license)' \
    "$package/package.json"
done > "$staging/VERSIONS"
echo "$want" > "$staging/.lock-sha256"
# Swap in the complete tree at once: a failed run leaves the previous vendor/ untouched.
rm -rf "$dest.old"
[ -d "$dest" ] && mv "$dest" "$dest.old"
mkdir -p "$(dirname "$dest")"
mv "$staging" "$dest"
rm -rf "$dest.old"
echo "vendored $(cat "$dest/VERSIONS") into ${dest#"$root"/}"
