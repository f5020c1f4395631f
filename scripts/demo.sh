#!/usr/bin/env bash
# Install the library and reconstruct the bundled example on the embedded
# defaults: local files, no servers. Writes out/angle_pipe.ply and its JSON report.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
mkdir -p out
.venv/bin/geola reconstruct examples/angle_pipe.ply -o out/angle_pipe.ply "$@"
echo "mesh: out/angle_pipe.ply  report: out/angle_pipe.json"
