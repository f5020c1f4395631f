#!/usr/bin/env bash
# Install what the tests need, start Redis if nothing answers on 127.0.0.1:6379,
# and run the whole suite. SeaweedFS (S3) is started by the tests themselves.
# Extra arguments go to pytest. Exits non-zero on any failure or if no test ran.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d (the peer methods in the evaluation) needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
    apt-get install -y -q libusb-1.0-0 >/dev/null || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
fi
# The dashboard's browser test drives Debian's chromium with its chromedriver; the
# dashboard's three.js comes from the npm registry (scripts/build_dashboard.sh).
missing=""
command -v npm >/dev/null || missing="$missing npm"
[ -x /usr/bin/chromium ] || missing="$missing chromium"
[ -x /usr/bin/chromedriver ] || missing="$missing chromium-driver"
if [ -n "$missing" ]; then
    apt-get install -y -q $missing >/dev/null || { apt-get update -q >/dev/null && apt-get install -y -q $missing >/dev/null; }
fi
bash scripts/install.sh service,peers,test,dev

redis_up() { .venv/bin/python -c "import redis,sys; redis.Redis(host='127.0.0.1', port=6379, socket_timeout=1).ping()" 2>/dev/null; }
if ! redis_up; then
    if ! command -v redis-server >/dev/null; then
        apt-get install -y -q redis-server >/dev/null || { apt-get update -q >/dev/null && apt-get install -y -q redis-server >/dev/null; }
    fi
    redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no >/dev/null
    for _ in $(seq 50); do redis_up && break; sleep 0.1; done
    redis_up || { echo "test.sh: could not start Redis on 127.0.0.1:6379" >&2; exit 1; }
fi

.venv/bin/ruff check .
# pytest exits 5 when it collects nothing: that is a failure here too.
exec .venv/bin/python -m pytest "$@"
