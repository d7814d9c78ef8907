#!/usr/bin/env bash
# Measures tasklevel against its JAX peer (benches/peers/jax_anchor.py: the same
# numerical work in JAX, jit on CPU, float64) in one sitting and prints the ratio table.
# Run benches/peers.sh --help for the options.
set -euo pipefail

usage() {
    cat <<'EOF'
Usage: benches/peers.sh [options]

Times tasklevel's train step, moment propagation (+ VJP) and multi-start plan against
the same work in JAX (benches/peers/jax_anchor.py) in one sitting, and prints a table of
the medians and their ratios. Steps:

  1. a Python venv with jax, optax and numpy (created once, then reused from its cache
     directory; about 30 s and ~400 MB the first time, from PyPI),
  2. cargo bench --no-run of the nn (tasklevel-models) and plan (tasklevel-ddp) benches,
  3. per round: jax_anchor.py --threads 1, the nn bench with --peers, the plan bench
     with --peers, and jax_anchor.py --threads 2 (for the 2-thread plan line),
  4. the table (benches/peers/table.py).

About 3–4 min per round on a 2-core machine after the build (measured under other
jobs, load average ~6: 2 min 45 s for one round, 11 min 45 s for --rounds 3).

Options:
  --rounds N      repeat step 3 N times, alternating the two sides; each figure is then
                  the smallest of its per-round medians (default 1)
  --reps N        timed calls per figure for the µs-scale figures, both sides; the plans
                  get N/20 (at least 5) (default 1000)
  --no-threads2   skip the 2-thread runs (and the 2-thread plan line)
  --venv DIR      the venv (default: $PEERS_VENV, else ~/.cache/tasklevel-peers)
  --keep DIR      keep the raw outputs of every run in DIR (default: a temporary
                  directory, removed at the end)
  -h, --help      this text

Environment: PEERS_VENV (the venv directory), CARGO (the cargo to use).
EOF
}

die() {
    echo "peers.sh: $*" >&2
    exit 1
}

ROUNDS=1
REPS=1000
THREADS2=1
VENV="${PEERS_VENV:-${HOME:-/tmp}/.cache/tasklevel-peers}"
KEEP=""
while [ $# -gt 0 ]; do
    case "$1" in
    -h | --help)
        usage
        exit 0
        ;;
    --rounds | --reps | --venv | --keep)
        [ $# -ge 2 ] || die "$1 needs a value"
        case "$1" in
        --rounds) ROUNDS="$2" ;;
        --reps) REPS="$2" ;;
        --venv) VENV="$2" ;;
        --keep) KEEP="$2" ;;
        esac
        shift 2
        ;;
    --no-threads2)
        THREADS2=0
        shift
        ;;
    *) die "unknown argument '$1' (see --help)" ;;
    esac
done
case "$ROUNDS" in '' | *[!0-9]* | 0) die "--rounds takes a positive integer, got '$ROUNDS'" ;; esac
case "$REPS" in '' | *[!0-9]* | 0) die "--reps takes a positive integer, got '$REPS'" ;; esac
PLAN_REPS=$((REPS / 20 > 5 ? REPS / 20 : 5))

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
CARGO="${CARGO:-cargo}"
START=$(date +%s)
LOAD_START=$(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo '?')

# ---- prerequisites ----
command -v python3 >/dev/null 2>&1 ||
    die "python3 not found: install Python 3.10 or newer (with its venv module, e.g. the python3-venv package on Debian/Ubuntu)"
python3 -c 'import sys; sys.exit(0 if sys.version_info >= (3, 10) else 1)' ||
    die "python3 is $(python3 -c 'import platform; print(platform.python_version())'); jax needs Python 3.10 or newer"
command -v "$CARGO" >/dev/null 2>&1 || die "cargo not found: install Rust (https://rustup.rs)"

# ---- the venv (cached) ----
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c 'import jax, optax, numpy' >/dev/null 2>&1; then
    echo "peers.sh: using the venv $VENV" >&2
else
    python3 -c 'import venv, ensurepip' >/dev/null 2>&1 ||
        die "python3 has no working venv module (no ensurepip): install it (e.g. apt-get install python3-venv) and run again"
    echo "peers.sh: creating the venv $VENV (jax, optax, numpy from PyPI; once)" >&2
    mkdir -p "$(dirname "$VENV")"
    python3 -m venv "$VENV" || die "python3 -m venv $VENV failed"
    "$VENV/bin/python" -m pip install --quiet jax optax numpy ||
        die "pip install jax optax numpy into $VENV failed (is PyPI reachable?); remove $VENV and run again"
    "$VENV/bin/python" -c 'import jax, optax, numpy' || die "the venv $VENV cannot import jax/optax/numpy"
fi
PY="$VENV/bin/python"

# ---- raw outputs ----
if [ -n "$KEEP" ]; then
    mkdir -p "$KEEP"
    RAW="$(cd "$KEEP" && pwd)"
else
    RAW="$(mktemp -d "${TMPDIR:-/tmp}/tasklevel-peers.XXXXXX")"
    trap 'rm -rf "$RAW"' EXIT
fi

# ---- the tasklevel benches, built once (release profile) ----
echo "peers.sh: building the nn and plan benches (cargo bench --no-run)" >&2
(cd "$ROOT" && "$CARGO" bench --no-run --message-format=json-render-diagnostics \
    -p tasklevel-models -p tasklevel-ddp --bench nn --bench plan) >"$RAW/build.json" ||
    die "cargo bench --no-run failed"
read -r NN_BIN PLAN_BIN < <(python3 - "$RAW/build.json" <<'EOF'
import json, sys
exe = {}
for line in open(sys.argv[1]):
    try:
        m = json.loads(line)
    except ValueError:
        continue
    t = m.get("target", {})
    if m.get("reason") == "compiler-artifact" and "bench" in t.get("kind", []) and m.get("executable"):
        exe[t["name"]] = m["executable"]
print(exe.get("nn", "-"), exe.get("plan", "-"))
EOF
)
[ -x "$NN_BIN" ] && [ -x "$PLAN_BIN" ] || die "could not find the built nn/plan bench executables"

# 2-thread runs: XLA sizes its pool to the CPUs in the affinity mask, so on a larger
# machine both sides' 2-thread runs are held to two CPUs.
NCPU=$(python3 -c 'import os; print(len(os.sched_getaffinity(0)))')
PIN=()
if [ "$THREADS2" = 1 ]; then
    if [ "$NCPU" -lt 2 ]; then
        echo "peers.sh: only $NCPU CPU available, skipping the 2-thread runs" >&2
        THREADS2=0
    elif [ "$NCPU" -gt 2 ]; then
        command -v taskset >/dev/null 2>&1 || die "$NCPU CPUs and no taskset to hold the 2-thread runs to two (use --no-threads2)"
        CPUS=$(python3 -c 'import os; print(",".join(map(str, sorted(os.sched_getaffinity(0))[:2])))')
        PIN=(taskset -c "$CPUS")
    fi
fi

run() { # name, command...: runs it, output to $RAW/name.out (stderr to name.err)
    local name="$1"
    shift
    echo "peers.sh: [$name] $*" >&2
    "$@" >"$RAW/$name.out" 2>"$RAW/$name.err" || {
        tail -n 20 "$RAW/$name.err" >&2
        die "$name failed (output above)"
    }
}

for k in $(seq 1 "$ROUNDS"); do
    run "jax-t1-$k" "$PY" "$HERE/peers/jax_anchor.py" --threads 1 --reps "$REPS"
    run "nn-$k" "$NN_BIN" --peers --reps "$REPS"
    run "plan-$k" "$PLAN_BIN" --peers --reps "$PLAN_REPS"
    if [ "$THREADS2" = 1 ]; then
        run "jax-t2-$k" "${PIN[@]}" "$PY" "$HERE/peers/jax_anchor.py" --threads 2 --reps "$REPS"
    fi
done

# ---- the table ----
echo
echo "tasklevel vs JAX, $(date -u '+%Y-%m-%d %H:%M UTC'), $(uname -m), $NCPU CPUs, load average $LOAD_START at the start, $(cut -d' ' -f1-3 /proc/loadavg 2>/dev/null || echo '?') at the end"
grep -h '^# jax' "$RAW"/jax-t1-1.err | head -n 1 || true
grep -h '^# tasklevel' "$RAW"/nn-1.out "$RAW"/plan-1.out || true
echo
python3 "$HERE/peers/table.py" "$RAW"
echo
echo "one sitting: $(($(date +%s) - START)) s"
