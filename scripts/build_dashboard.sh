#!/usr/bin/env bash
# Vendor the dashboard's front-end packages (three.js, from the npm registry, pinned
# in service/dashboard/package-lock.json) into service/dashboard/static/vendor/, so
# the dashboard works offline (no CDN). Idempotent: skipped when the lock file is
# unchanged since the last build. Called by scripts/install.sh for the service extra.
set -euo pipefail
cd "$(dirname "$0")/../service/dashboard"
out=static/vendor
stamp="$out/.lock-sha256"
digest="$(sha256sum package-lock.json | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$digest" ] && [ -f "$out/three.module.js" ]; then
    exit 0
fi
if ! command -v npm >/dev/null; then
    echo "build_dashboard.sh: npm not found; the dashboard at / needs it (apt-get install npm)" >&2
    exit 1
fi
npm ci --no-audit --no-fund --loglevel=error >/dev/null
rm -rf "$out" && mkdir -p "$out/addons/controls"
cp node_modules/three/build/three.module.js node_modules/three/build/three.core.js "$out/"
cp node_modules/three/examples/jsm/controls/OrbitControls.js "$out/addons/controls/"
cp node_modules/three/LICENSE "$out/three-LICENSE"
echo "$digest" > "$stamp"
