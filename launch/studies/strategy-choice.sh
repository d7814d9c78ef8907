#!/usr/bin/env bash
# The strategy-choice study, then each run's final models on the 20 held-out contexts
# three ways: choosing between tipping and shaking, always tipping, always shaking.
# Prints one line per run and way (its mean |poured - target|), and the means over seeds.
# Usage: launch/studies/strategy-choice.sh [OUT_DIR] [launcher study flags]
set -euo pipefail
cd "$(dirname "$0")/../.."
out="${1:-runs/strategy-choice-$(date +%s)}"
shift || true
cargo build --release --workspace --bins
bin="$(realpath "${CARGO_TARGET_DIR:-target}")/release/launcher"
out="$(realpath -m "$out")"
if [ ! -f "$out/summary.txt" ]; then
  (cd launch && "$bin" study studies/strategy-choice.toml --out "$out" -q "$@")
fi
for run in "$out"/runs/*; do
  for way in tip,shake tip shake; do
    err=$("$bin" evaluate "$run" --contexts 20 --strategies "$way" --quiet \
      --out "$run/evaluate-${way/,/-}.csv" | sed -n 's/.*mean |poured - target| \([0-9.]*\).*/\1/p')
    echo "$(basename "$run") $way $err"
  done
done | tee "$out/choice.txt"
awk '{ s[$2] += $3; n[$2]++ } END { for (w in s) printf "mean over %d runs, %s: %.4f\n", n[w], w, s[w] / n[w] }' \
  "$out/choice.txt"
