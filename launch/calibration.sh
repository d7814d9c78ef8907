#!/usr/bin/env bash
# Calibration of a study's models: relearns every run of CONFIG in STUDY_DIR offline
# (`learner --replay`, which gives the same models as the run) and scores each stage's
# prequential predictions from sample FROM on (each sample predicted by the model
# trained on the samples before it), then prints per stage output the share of outcomes
# within ±1σ and ±2σ (a Gaussian: 68 % / 95 %), pooled over the runs.
# Usage: launch/calibration.sh STUDY_DIR CONFIG [FROM (default 20)]
# LEARNER=path/to/learner uses that binary (e.g. the build that wrote the runs) instead of
# building target/release/learner.
set -euo pipefail
cd "$(dirname "$0")/.."
study=${1:?usage: launch/calibration.sh STUDY_DIR CONFIG [FROM]}
config=${2:?usage: launch/calibration.sh STUDY_DIR CONFIG [FROM]}
from=${3:-20}
learner=${LEARNER:-}
if [ -z "$learner" ]; then
  cargo build --release --workspace --bins --quiet
  learner=target/release/learner
fi
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
n=0
for run in "$study"/runs/"$config"-seed*/; do
  [ -f "$run/transitions.log" ] || continue
  name=$(basename "$run")
  "$learner" --replay "$run" --score-from "$from" --out "$out/$name" --quiet >/dev/null
  n=$((n + 1))
done
if [ "$n" -eq 0 ]; then
  echo "no run of config $config in $study/runs" >&2
  exit 2
fi
echo "calibration of $config ($n runs of $study), prequential predictions from sample $from on:"
cat "$out"/*/calibration.csv | awk -F, '
  $1 == "stage" { next }
  { key = $1 " " $2 " " $3; if (!(key in n)) order[++k] = key
    n[key] += $4; a[key] += $4 * $5; b[key] += $4 * $6 }
  END { printf "%-34s %8s %8s %8s\n", "stage output", "scored", "±1σ", "±2σ"
        for (i = 1; i <= k; i++) { key = order[i]
          printf "%-34s %8d %7.0f%% %7.0f%%\n", key, n[key], 100 * a[key] / n[key], 100 * b[key] / n[key] } }'
