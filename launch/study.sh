#!/usr/bin/env bash
# Builds every process in release and runs a study (a file, or a name in launch/studies/).
# Usage: launch/study.sh NAME_OR_FILE [launcher study flags, e.g. --seeds 1,2 --episodes 20]
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -eq 0 ] || [ "${1:0:1}" = "-" ]; then
  echo "usage: launch/study.sh NAME_OR_FILE [--seeds 1,2,3] [--episodes N] [--parallel K] [--out DIR] [--quiet]" >&2
  echo "studies: $(cd launch/studies && ls *.toml | sed 's/\.toml$//' | tr '\n' ' ')" >&2
  exit 2
fi
cargo build --release --workspace --bins
exec "${CARGO_TARGET_DIR:-target}/release/launcher" study "$@"
