#!/usr/bin/env bash
# Issue 16's GPU measurements in one job, most important first, each step under its own time
# limit so that one slow step cannot take the rest with it:
#   1. bench_sim forward curve at batches 65,536 to 1,048,576 (1.28 s horizons) with --roofline;
#   2. the same forward curve with the code at BEFORE (the baseline, same machine, same job);
#   3. bench_sim value_and_grad at 65,536 and 262,144 with --roofline;
#   4. bench_scale: one tuning step over 1,048,576 scenarios, time, peak memory, memory fits;
#   5. jaxslide tune --config configs/tune_gpu.toml twice on one fresh compilation cache
#      (cold, then warm), each timed as a whole;
#   6. the closed loop with the lstm estimator against ideal (bench_estimator --loop-only);
#   7. forward with --unroll 4 and 8, and with XLA's command buffers off, at 262,144 and
#      1,048,576, next to a plain run of the same batches;
#   8. the curves to the memory limit: forward to 8,388,608, the gradient to 2,097,152.
#
#   bash benchmarks/gpu_suite.sh OUT [BEFORE]
#   git worktree add /tmp/before dbc90b3 && bash benchmarks/gpu_suite.sh /tmp/gpu /tmp/before
#
# OUT gets one JSON and one log per step (NAME.json, NAME.log ending in "exit N"; 124: the
# step ran past its limit), tune_cold/ and tune_warm/ (the runs' folders) and steps.log (the
# seconds since the start at which each step ended). Without BEFORE step 2 is skipped.
# Environment: ONLY="forward gradient ..." runs those steps alone (the step names above: forward,
# forward_before, gradient, scale, tune (both runs), lstm, unroll1, unroll4, unroll8,
# command_buffers_off, forward_big, gradient_big), for a job split over calls with a time
# limit; the steps' own limits add up to 20 minutes. PACK=FILE.tgz re-packs OUT into FILE after
# every step, so a job stopped from outside keeps a whole archive of what it had measured.
# EXTRA_PATH=DIR puts DIR on every step's PYTHONPATH (packages installed with pip --target).
# QUICK=1 runs every step at toy sizes (a smoke run for any machine, CPU included).
set -u
HERE="$(cd "$(dirname "$0")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
OUT="$(mkdir -p "$1" && cd "$1" && pwd)"
BEFORE="${2:+$(cd "$2" && pwd)}"
PYTHON="${PYTHON:-python3}"
PACK="${PACK:-}"
T0=$(date +%s)
CACHE="${TMPDIR:-/tmp}/gpu_suite_cache.$$"  # the tuning runs' compilation cache, fresh per job
cd "$ROOT"
export PYTHONUNBUFFERED=1

if [ "${QUICK:-0}" = 1 ]; then
    FWD=64,128 GRAD=64,128 H=0.1 SCALE=(--count 128 --horizon 0.1
    --memory-batches 32,64) TUNE="$HERE/seeded/tune.toml" LOOP=(--loop-batch 64
    --loop-horizon 0.1 --loop-repeats 1) MID=64,128 FWD_BIG=256 GRAD_BIG=256 LIMIT=300
else
    FWD=65536,262144,1048576 GRAD=65536,262144 H=1.28 SCALE=(--count 1048576)
    TUNE=configs/tune_gpu.toml LOOP=(--loop-batch 65536 --loop-horizon 1.28) MID=262144,1048576
    FWD_BIG=2097152,4194304,8388608 GRAD_BIG=524288,1048576,2097152 LIMIT=
fi

want() { [ -z "${ONLY:-}" ] || [[ " $ONLY " == *" $1 "* ]]; }
step_done() {  # name, exit status
    echo "$1: exit $2" | tee -a "$OUT/$1.log"
    echo "$(( $(date +%s) - T0 )) s $1 exit $2" >> "$OUT/steps.log"
    if [ -n "$PACK" ]; then
        tar -czf "$PACK.tmp" -C "$(dirname "$OUT")" "$(basename "$OUT")" && mv "$PACK.tmp" "$PACK"
    fi
}
run() {  # name, time limit [s], then the command, run in CODE (default: this checkout) with
    # CODE on PYTHONPATH; GROUP: the step's name for ONLY (default the name); the log gets the
    # step's wall time
    local name=$1 limit=${LIMIT:-$2} code=${CODE:-$ROOT} start status; shift 2
    want "${GROUP:-$name}" || return 0
    start=$(date +%s%N)
    (cd "$code" && PYTHONPATH="$code:$code/deploy${EXTRA_PATH:+:$EXTRA_PATH}" \
        timeout "$limit" "$@" > "$OUT/$name.log" 2>&1)
    status=$?
    echo "wall_ms $(( ($(date +%s%N) - start) / 1000000 ))" >> "$OUT/$name.log"
    step_done "$name" $status
}
sim() {  # name, time limit, then bench_sim arguments
    local name=$1 limit=$2; shift 2
    run "$name" "$limit" "$PYTHON" benchmarks/bench_sim.py --horizon "$H" --baseline-count 8 \
        --json "$OUT/$name.json" "$@"
}
tune() {  # name, time limit: jaxslide tune on the suite's compilation cache
    GROUP=tune JAXSLIDE_COMPILE_CACHE="$CACHE" run "$1" "$2" "$PYTHON" -m jaxslide tune \
        --config "$TUNE" --out "$OUT/$1" --no-progress
}

nvidia-smi > "$OUT/nvidia-smi.txt" 2>&1
sim forward 120 --roofline --batches "$FWD" --no-grad
[ -n "$BEFORE" ] && CODE="$BEFORE" sim forward_before 90 --batches "$FWD" --no-grad
sim gradient 100 --roofline --batches "$GRAD"
run scale 120 "$PYTHON" benchmarks/bench_scale.py "${SCALE[@]}" --json "$OUT/scale.json"
want tune && rm -rf "$CACHE"
tune tune_cold 90
tune tune_warm 60
run lstm 110 "$PYTHON" benchmarks/bench_estimator.py --loop-only --loop-flax "${LOOP[@]}" \
    --json "$OUT/lstm.json"
sim unroll1 60 --batches "$MID" --no-grad
sim unroll4 60 --batches "$MID" --no-grad --unroll 4
sim unroll8 60 --batches "$MID" --no-grad --unroll 8
XLA_FLAGS="${XLA_FLAGS:-} --xla_gpu_enable_command_buffer=" sim command_buffers_off 60 \
    --batches "$MID" --no-grad
sim forward_big 120 --batches "$FWD_BIG" --no-grad
sim gradient_big 150 --batches "$GRAD_BIG"
rm -rf "$CACHE"
echo "done in $(( $(date +%s) - T0 )) s; results in $OUT"
