#!/usr/bin/env bash
# Seeded outputs of the command line, to show that a change leaves results as they were:
# simulate (exact and smooth), Experiment A, a small tuning run with each optimiser and a
# sensitivity study, every one from fixed seeds, with the jaxslide code at CODE (default:
# this checkout). Compare two such folders with benchmarks/compare_outputs.py.
#
#   bash benchmarks/seeded_outputs.sh OUT [CODE]
#   git worktree add /tmp/old REV && bash benchmarks/seeded_outputs.sh /tmp/before /tmp/old
#   python benchmarks/compare_outputs.py /tmp/before /tmp/after
#
# About 5 minutes on the 2-core CPU. Code from before the objective's terms were renamed
# (transient_time, secondary_collisions) needs seeded/tune.toml with the old names.
set -u
HERE="$(cd "$(dirname "$0")" && pwd)"
OUT="$(mkdir -p "$1" && cd "$1" && pwd)"
CODE="$(cd "${2:-$HERE/..}" && pwd)"
PYTHON="${PYTHON:-python3}"
export PYTHONPATH="$CODE:$CODE/deploy"
cd "$CODE"  # python -m puts the working folder first on sys.path
run() {  # name, then the jaxslide arguments
    local name=$1; shift
    "$PYTHON" -m jaxslide.cli "$@" --out "$OUT/$name" > "$OUT/$name.log" 2>&1
    echo "$name: exit $?"
}
run sim simulate --config "$HERE/seeded/sim.toml"
run sim_smooth simulate --config "$HERE/seeded/sim_smooth.toml"
run exp experiment paper-speeds --repetitions 2 --horizon 4 --no-plots
run tune_adam tune --config "$HERE/seeded/tune.toml" --no-progress
run tune_cma tune --config "$HERE/seeded/tune.toml" --method cmaes --no-progress
run sens sensitivity --config "$HERE/seeded/sim.toml" --count 12 --fd-samples 2 --horizon 2 \
    --no-plots --per-scenario
