#!/usr/bin/env bash
# The MuJoCo figures of BENCHMARKS.md (MuJoCo C against MJX), from the repository root on a GPU machine:
#   bash benchmarks/gpu_mujoco.sh PART [OUTDIR]
# PART:
#   bench TASK...    Ours+QAvg's client-updates/s at K = 5, 5 x 5 seeds and 500 on both engines; the pieces of
#                    a step at K = 5 on MuJoCo C for halfcheetah; a gym:ID task at K = 5 on its host path.
#                    ENGINES (default mujoco,mjx) and SIZES (default "small large": K = 5 with 1 and 5 seeds,
#                    K = 500) narrow it
#   curve LIMIT      halfcheetah, psi = 0, QAvg and Ours+QAvg side by side on the paper's schedule, 5 clients x
#                    100 rounds x 10,000 steps, resumed from runs/curve where an earlier call left it
#   profile TASK...  where the env piece's time goes on MuJoCo C at K = 5 and 500: benchmarks/profile_env.py's
#                    rows with the traces' summary; the jax.profiler traces themselves, tens of MB, go to
#                    TRACES, default runs/traces; BATCHES (a comma list) for other sizes
#   hostcall TASK... Ours+QAvg at K = 5, 1 and 5 seeds, through jax.pure_callback (FDRL_PURE_CALLBACK=1), the
#                    pipeline's host call, and that with `--update-order sample-first` (the physics beside
#                    the update), alternated ALTERNATIONS times, default 3
#   workers TASK...  Ours+QAvg at 5 x 5 seeds and K = 500 on MuJoCo C with the physics in a pool of threads
#                    (--host-workers 0) and in worker processes: each of COUNTS (a space list, default
#                    "auto") polling for their next message before they sleep for each of SPINS microseconds
#                    (a space list, default "0"; FDRL_WORKER_SPIN_US), alternated ALTERNATIONS times, default 1
# Each step has its own limit (timeout's SIGTERM lets a run finish its round and checkpoint). SMALL=1 shrinks
# every size, to check the script on a CPU.
set -uo pipefail
part=${1:?part: bench TASK..., hostcall TASK..., workers TASK..., curve LIMIT or profile TASK...}
shift
out=${OUT:-bench-out}
mkdir -p "$out"
fdrl=${FDRL:-fdrl}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || true
quiet() { grep --line-buffered -v -e "^Failed to import" -e "settotalmass" -e "warnings.warn" -e "UserWarning" \
  -e "Deprecat" -e "spec.compile" -e "MjSpec"; }
if [[ -n ${SMALL:-} ]]; then
  sizes=(--hidden 16 --batch-size 8) run_sizes=(--td3.hidden 16 --td3.batch-size 8) steps=5 k1=2 k2=4 seeds=2
  round=200 rounds=3
else
  sizes=() run_sizes=() steps=${STEPS:-200} k1=5 k2=500 seeds=5 round=10000 rounds=100
fi

bench() {  # bench NAME LIMIT TASK CLIENTS SEEDS [ARGS...]: Ours+QAvg's client-updates/s (both engines)
  local name=$1 limit=$2 task=$3 clients=$4 seeds=$5
  shift 5
  echo "== $name (limit $limit s)"
  timeout -k 10 "$limit" $fdrl bench --task "$task" --method Ours+QAvg --clients "$clients" --seeds "$seeds" \
    --steps "$steps" --repeats 3 "${sizes[@]}" "$@" --out "$out/$name.json" 2>&1 | quiet \
    | tee "$out/$name.log" | grep --line-buffered -E "client-updates/s|rror|does not fit"
}

curve() {  # curve METHOD LIMIT: one run of the paper's schedule on MuJoCo C, resumed where it stopped
  local resume=()
  [[ -d runs/curve/$1 ]] && resume=(--resume)
  timeout -k 120 "$2" $fdrl run --task halfcheetah --method "$1" --clients "$k1" --rounds "$rounds" \
    --local-steps "$round" --chunk-rounds 1 --env.backend mujoco --checkpoint-every 5 --no-progress \
    "${run_sizes[@]}" "${resume[@]}" --out runs/curve --name "$1" >> "$out/curve-$1.log" 2>&1
  echo "   $1 rc $?"
}

case $part in
  bench)
    engines=${ENGINES:-mujoco,mjx} sizes_wanted=${SIZES:-small large}
    for task in "$@"; do
      if [[ $task == gym:* ]]; then  # gymnasium's own MuJoCo C, stepped on the host: K = 5 only
        bench "${task#gym:}" "${LIMIT_SMALL:-240}" "$task" "$k1" 1
        continue
      fi
      extra=(--backend "$engines")
      [[ $task == halfcheetah ]] && extra+=(--pieces "$k1")
      [[ $sizes_wanted == *small* ]] && bench "$task-small" "${LIMIT_SMALL:-240}" "$task" "$k1" "1,$seeds" "${extra[@]}"
      [[ $sizes_wanted == *large* ]] && bench "$task-large" "${LIMIT_LARGE:-120}" "$task" "$k2" 1 --backend "$engines"
    done
    ;;
  curve)
    limit=${1:?curve LIMIT (seconds)}
    echo "== curves (limit $limit s each, side by side)"
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45  # two processes on one card
    curve QAvg "$limit" &
    curve Ours+QAvg "$limit" &
    wait
    grep -h -E "round|rror" "$out"/curve-*.log | quiet | tail -n 40
    for run in runs/curve/*/; do  # what the report needs, without the checkpoints
      mkdir -p "$out/curve/$(basename "$run")"
      find "$run" -maxdepth 2 -type f \( -name "*.json" -o -name "*.jsonl" -o -name "*.csv" \) \
        -exec cp {} "$out/curve/$(basename "$run")/" \;
    done
    ;;
  hostcall)  # jax.pure_callback, the pipeline's host call, and that with the physics beside the update
    for task in "$@"; do
      for ((i = 1; i <= ${ALTERNATIONS:-3}; i++)); do
        FDRL_PURE_CALLBACK=1 bench "$task-pure-$i" "${LIMIT_SMALL:-240}" "$task" "$k1" "1,$seeds" --backend mujoco
        bench "$task-direct-$i" "${LIMIT_SMALL:-240}" "$task" "$k1" "1,$seeds" --backend mujoco
        bench "$task-ahead-$i" "${LIMIT_SMALL:-240}" "$task" "$k1" "1,$seeds" --backend mujoco \
          --update-order sample-first
      done
    done
    ;;
  workers)
    for task in "$@"; do
      for ((i = 1; i <= ${ALTERNATIONS:-1}; i++)); do
        for variant in 0:0 $(for c in ${COUNTS:-auto}; do printf "$c:%s " ${SPINS:-0}; done); do
          w=${variant%%:*} spin=${variant#*:}
          export FDRL_WORKER_SPIN_US=$spin
          bench "$task-workers$w-spin$spin-$i" "${LIMIT_SMALL:-240}" "$task" "$k1" "$seeds" --backend mujoco \
            --host-workers "$w"
          bench "$task-large-workers$w-spin$spin-$i" "${LIMIT_LARGE:-120}" "$task" "$k2" 1 --backend mujoco \
            --host-workers "$w"
        done
      done
    done
    unset FDRL_WORKER_SPIN_US
    ;;
  profile)
    for task in "$@"; do
      echo "== profile $task (limit ${LIMIT_PROFILE:-240} s)"
      timeout -k 10 "${LIMIT_PROFILE:-240}" ${PYTHON:-python3} benchmarks/profile_env.py --task "$task" \
        --batches "${BATCHES:-$k1,$k2}" --steps "$steps" --trace "${TRACES:-runs/traces}" --out "$out/profile-$task.json" 2>&1 | quiet
    done
    ;;
  *) echo "part: got $part; allowed: bench TASK..., hostcall TASK..., workers TASK..., curve LIMIT, profile TASK..."
     exit 2 ;;
esac
