#!/usr/bin/env bash
# The GPU benchmarks of BENCHMARKS.md in one call on a GPU machine, from the repository root:
#   bash benchmarks/gpu.sh [OUTDIR]            (STEPS="compile small ..." runs only those steps; names below)
# Each step has its own time limit (seconds, env vars below) so that a slow one cannot starve the rest;
# every row is written to OUTDIR as it comes (fdrl bench --out), and a short summary is printed last.
# Where fdrl is not installed (a bare machine with jax preinstalled), set FDRL="python3 -m experiments.cli"
# with the repository on PYTHONPATH.
set -uo pipefail
out=${1:-bench-out}
mkdir -p "$out"
fdrl=${FDRL:-fdrl}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true

step() {  # step NAME LIMIT ARGS...: one fdrl bench call, its log in OUTDIR/NAME.log
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit} s): fdrl $*"
  timeout -k 10 "$limit" $fdrl "$@" --out "$out/$name.json" 2>&1 | grep -v -e "^Failed to import" -e "settotalmass" \
    -e "warnings.warn" -e "UserWarning" | tee "$out/$name.log" | grep -E "client-updates/s|ST \+ AM|SB3|error"
  echo "   rc ${PIPESTATUS[0]}"
}

run() {  # run NAME LIMIT CMD...: any command, its log in OUTDIR/NAME.log
  local name=$1 limit=$2
  shift 2
  echo "== $name (limit ${limit} s): $*"
  timeout -k 10 "$limit" "$@" 2>&1 | grep -v -e "^Failed to import" -e "settotalmass" -e "warnings.warn" \
    -e "UserWarning" > "$out/$name.log"
  echo "   rc ${PIPESTATUS[0]}"
  grep -E "run\(s\) x|error|== |matmul|per step" "$out/$name.log"
}
py=${PYTHON:-python3}

want() { [[ -z ${STEPS:-} || " $STEPS " == *" $1 "* ]]; }  # STEPS="compile small ...": only those steps

# the full round's compile time and memory, each task of Tables 1 and 2 (one cell per MuJoCo task), in three
# processes side by side (compiling is host work; the GPU is not used), so each figure is an upper bound
if want compile; then
  t1() { local IFS=,; echo "${*/%/-ours+qavg-obs_noise0}"; }
  export XLA_PYTHON_CLIENT_PREALLOCATE=false  # three processes share the card's memory while compiling
  run compile-table1a "${LIMIT_COMPILE:-300}" $fdrl table 1 --only "$(t1 halfcheetah hopper)" --compile-only &
  run compile-table1b "${LIMIT_COMPILE:-300}" $fdrl table 1 --only "$(t1 walker2d ant)" --compile-only &
  { run compile-table1c "${LIMIT_COMPILE:-300}" $fdrl table 1 --only "$(t1 humanoid)" --compile-only
    run compile-table2 "${LIMIT_COMPILE:-300}" $fdrl table 2 --only ours+fedkl --compile-only; } &
  wait
  unset XLA_PYTHON_CLIENT_PREALLOCATE
fi
# Pendulum at small K, beside plain TD3 and SB3
want small && step pendulum-small "${LIMIT_SMALL:-150}" bench --task pendulum --clients 5,50 --steps 100 --repeats 3 --plain --peer 1
# XLA's command buffers (CUDA graphs) A/B: off, the default, and with the schedule's conditionals and the
# loops inside the graph (each conditional or loop iteration otherwise waits on the host for its predicate)
xla_ab() {  # xla_ab NAME LIMIT ARGS...: the same fdrl call under each of the three settings
  local name=$1 limit=$2 cb=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN v
  shift 2
  for v in "off:--xla_gpu_enable_command_buffer=" "default:" "cond-while:--xla_gpu_enable_command_buffer=$cb,CONDITIONAL,WHILE"; do
    XLA_FLAGS="${v#*:}" step "$name-${v%%:*}" "$limit" "$@"
  done
}
want xla && xla_ab xla "${LIMIT_XLA:-100}" bench --task pendulum --clients 5,500 --steps 100 --repeats 3
# the same on halfcheetah at K = 5, where MJX's solver loops set the step's time
want xla-mjx && xla_ab xla-mjx "${LIMIT_XLA_MJX:-120}" bench --task halfcheetah --backend mjx --clients 5 --steps 50 --repeats 3
# kernel by kernel: the critic, actor and AM pieces and the full step at K = 500
want trace && run trace "${LIMIT_TRACE:-200}" $py benchmarks/trace_pieces.py --clients 500 --out "$out/trace.json"
# the MJX tasks' env step with every client resetting on every step against the shared reset conditional
want reset && run reset "${LIMIT_RESET:-200}" $py benchmarks/shared_reset.py --tasks halfcheetah,hopper --batches 5,500
# halfcheetah (MJX): the full method at K = 5, 50, 500 beside SB3 on the same task
want halfcheetah && step halfcheetah "${LIMIT_HALFCHEETAH:-200}" bench --task halfcheetah --backend mjx --clients 5,50,500 --steps 50 --repeats 3 --peer 1
# Pendulum at the largest K, beside plain TD3 and SB3, with the piece-by-piece profile at K = 500
want pendulum && step pendulum "${LIMIT_PENDULUM:-200}" bench --task pendulum --clients 500,2000 --steps 100 --repeats 3 --plain \
  --peer 1 --pieces 500
# the MuJoCo tasks on MuJoCo C against MJX: benchmarks/gpu_mujoco.sh

echo "== summary"
table() { grep -E "│|┃" | sed 's/[│┃]/|/g' | tr -s ' '; }
for f in "$out"/*.log; do
  echo "-- $(basename "$f" .log)"
  sed -n '/piece by piece/,/full step/p' "$f" | table
  sed -n '/client-updates\/s on/,$p' "$f" | table
done
