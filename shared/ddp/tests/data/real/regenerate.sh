#!/bin/sh
# Regenerates the real-model fixtures of this directory from learning runs.
#
#   regenerate.sh LEARNER_BIN DEFAULT_RUN GENERALIZATION_RUN [REDUNDANT_RUN]
#
# LEARNER_BIN is the learner binary of the build that wrote the runs (its --export
# and --replay); the runs are those of README.md ("How they were made"). Run from
# the workspace root. Each fixture: the transitions of the first EPISODES episodes
# (the models are rebuilt from them at load time; `real_fixtures make` checks that
# the rebuilt models are the run's checkpoints, or those of `learner --replay
# --episodes EPISODES` when EPISODES is short of the run), states of episodes
# FIRST..FIRST+COUNT, and the oracle on an 81-point coarse grid.
set -eu
LEARNER=$1
DEFAULT=$2
GENERALIZATION=$3
REDUNDANT=${4:-}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
cargo build --release -p tasklevel-ddp --example real_fixtures
MAKE="${CARGO_TARGET_DIR:-target}/release/examples/real_fixtures make"

# fixture NAME RUN_DIR EPISODES FIRST:COUNT
fixture() {
    name=$1 run=$2 episodes=$3 range=$4
    "$LEARNER" --export "$run" --out "$WORK/$name.csv"
    total=$(($(tail -n 1 "$WORK/$name.csv" | cut -d, -f1) + 1))
    models="$run/models"
    if [ "$episodes" -lt "$total" ]; then
        "$LEARNER" --replay "$run" --episodes "$episodes" --out "$WORK/$name-replay" --quiet >/dev/null
        models="$WORK/$name-replay/models"
    fi
    $MAKE "$name" "$run" "$models" "$WORK/$name.csv" "$episodes" "$range" --grid 81
}

fixture default-s1-e60 "$DEFAULT" 60 50:6
fixture default-s1-e15 "$DEFAULT" 15 15:6
fixture generalization-s1-e100 "$GENERALIZATION" 100 90:6
if [ -n "$REDUNDANT" ]; then
    fixture redundant-generalization-s1-e60 "$REDUNDANT" 60 50:6
fi
