#!/usr/bin/env bash
# Create .venv and install the project with the given extras (idempotent: skipped
# when pyproject.toml and the extras are unchanged since the last install).
# Usage: scripts/install.sh [EXTRAS]   e.g. scripts/install.sh service,peers,test,dev
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$py" -m venv .venv
fi
spec="."
[ -n "$extras" ] && spec=".[${extras}]"
# The dashboard (served at / by the API): three.js from the npm registry, vendored
# into service/dashboard/static/vendor/ (idempotent, offline afterwards).
case ",$extras," in
    *,service,*) bash scripts/build_dashboard.sh || echo "install.sh: dashboard not built (the API works without it)" >&2 ;;
esac
stamp=".venv/.geola-install-$(echo "$extras" | tr ',' '-')"
digest="$(sha256sum pyproject.toml | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$digest" ]; then
    exit 0
fi
# torch is pinned to 2.13.0 in pyproject: pip takes the CPU wheel on disk.
.venv/bin/python -m pip install --quiet --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install --quiet -e "$spec"
echo "$digest" > "$stamp"
