#!/bin/sh
# Regenerates the real-model fixtures of this directory from learning runs.
#
#   regenerate.sh LEARNER_BIN RUNS_DIR [REDUNDANT_RUN_DIR]
#
# LEARNER_BIN is the learner binary of the build that wrote the runs (its --export
# and --replay); RUNS_DIR holds the study's <config>-seed<k> run directories. Run
# from the workspace root. Each fixture: models trained on the first EPISODES
# episodes (the run's final checkpoints when EPISODES is the run's length, else a
# replay of the cut log), states of episodes FIRST..FIRST+COUNT, and the oracle.
set -eu
LEARNER=$1
RUNS=$2
REDUNDANT=${3:-}
HERE=$(cd "$(dirname "$0")" && pwd)
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
cargo build --release -p tasklevel-ddp --example real_fixtures
MAKE="${CARGO_TARGET_DIR:-target}/release/examples/real_fixtures make"

# fixture NAME RUN_DIR EPISODES FIRST:COUNT [--rebuild]
fixture() {
    name=$1 run=$2 episodes=$3 range=$4
    shift 4
    "$LEARNER" --export "$run" --out "$WORK/$name.csv"
    total=$(($(tail -n 1 "$WORK/$name.csv" | cut -d, -f1) + 1))
    models="$run/models"
    if [ "$episodes" -lt "$total" ]; then
        mkdir -p "$WORK/$name-run"
        cp "$run/learner.toml" "$WORK/$name-run/"
        python3 "$HERE/cut_log.py" "$run/transitions.log" "$WORK/$name-run/transitions.log" "$episodes"
        "$LEARNER" --replay "$WORK/$name-run" --out "$WORK/$name-replay" --quiet >/dev/null
        models="$WORK/$name-replay/models"
    fi
    $MAKE "$name" "$run" "$models" "$WORK/$name.csv" "$episodes" "$range" "$@"
}

fixture fast-in-sample-s1-e60 "$RUNS/fast-in-sample-seed1" 60 50:6
fixture fast-prequential-s2-e60 "$RUNS/fast-prequential-seed2" 60 50:6
fixture fast-blend-s1-e60 "$RUNS/fast-blend-seed1" 60 50:6
fixture fast-in-sample-s2-e60 "$RUNS/fast-in-sample-seed2" 60 50:6
fixture fast-in-sample-s3-e15 "$RUNS/fast-in-sample-seed3" 15 15:6
fixture fast-prequential-s4-e15 "$RUNS/fast-prequential-seed4" 15 15:6
fixture online-in-sample-s1-e60 "$RUNS/online-in-sample-seed1" 60 54:6 --rebuild
if [ -n "$REDUNDANT" ]; then
    fixture redundant-fast-in-sample-s1-e60 "$REDUNDANT" 60 50:4
fi
