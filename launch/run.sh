#!/usr/bin/env bash
# Builds every process in release and runs a launch file (default: launch/default.toml).
# Usage: launch/run.sh [LAUNCH_FILE] [launcher flags, e.g. --seed 3 --episodes 20]
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --workspace --bins
if [ $# -gt 0 ] && [ -f "$1" ]; then
  file="$1"; shift
else
  file="launch/default.toml"
fi
exec target/release/launcher "$file" "$@"
