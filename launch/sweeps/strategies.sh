#!/usr/bin/env bash
# Tipping against shaking with `simulator sweep` (README, "Where each strategy wins"):
# in each fixed context of launch/sweeps/*.toml, 6 episodes (seeds 3-8) of every action
# of a grid, and per strategy its best action by mean return; on the varied contexts,
# each context's best tipping and best shaking pour. About 75 min on 2 cores.
#   launch/sweeps/strategies.sh [OUT_DIR]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$here/../.."
out="${1:-$root/runs/strategy-sweeps}"
mkdir -p "$out"
cargo build --release -p tasklevel-simulator --manifest-path "$root/Cargo.toml"
sim="$root/target/release/simulator"
grid=(--strategy tip,shake --shake-amplitude 0.003,0.006,0.012 --shake-frequency 2,4,8 --grasp 0.5)
for c in target-0.2 target-0.35 target-0.5 target-0.65 target-0.8 small-target-low-fill \
         large-target-low-fill small-target-narrow sticky; do
  echo "== $c"
  "$sim" sweep --config "$here/$c.toml" --seeds 3,4,5,6,7,8 "${grid[@]}" \
    --pour-x -0.01,0.01,0.03 --pour-z 0.06,0.1 --csv "$out/$c.csv" | tee "$out/$c.txt" | grep '^best'
done
"$sim" sweep --config "$here/varied.toml" --contexts 20 "${grid[@]}" \
  --pour-x -0.01,0.01,0.03 --pour-z 0.06 --csv "$out/varied.csv" > "$out/varied.txt"
"$sim" sweep --config "$here/varied-large-targets.toml" --contexts 20 --first-seed 2000000 \
  "${grid[@]}" --pour-x -0.01,0.01,0.03 --pour-z 0.06 --csv "$out/varied-large-targets.csv" \
  > "$out/varied-large-targets.txt"
tail -n 1 "$out/varied.txt" "$out/varied-large-targets.txt"
