#!/usr/bin/env bash
# The MuJoCo figures of BENCHMARKS.md (MuJoCo C against MJX), from the repository root on a GPU machine:
#   bash benchmarks/gpu_mujoco.sh PART [OUTDIR]
# PART: hc (halfcheetah's learner on both engines at K = 5 and 5 x 5 seeds, then its learning curves,
# QAvg and Ours+QAvg side by side) or rest (halfcheetah at K = 500, the other tasks at K = 5 on both
# engines, then at K = 500 on MuJoCo C). Each part fits one 10-minute command; each step has its own limit
# (timeout's SIGTERM lets a run finish its round, save and write it). SMALL=1 shrinks every size, to check
# the script on a CPU.
set -uo pipefail
part=${1:?part: hc or rest}
out=${2:-bench-out}
mkdir -p "$out"
fdrl=${FDRL:-fdrl}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || true
quiet() { grep --line-buffered -v -e "^Failed to import" -e "settotalmass" -e "warnings.warn" -e "UserWarning" -e "Deprecat"; }
if [[ -n ${SMALL:-} ]]; then
  sizes=(--hidden 16 --batch-size 8) steps=5 k1=2 k2=4 seeds=2 round=200 rounds=2
else
  sizes=() steps=200 k1=5 k2=500 seeds=5 round=10000 rounds=${ROUNDS:-30}
fi

bench() {  # bench NAME LIMIT TASK CLIENTS SEEDS ENGINES: Ours+QAvg's client-updates/s
  echo "== $1 (limit $2 s)"
  timeout -k 10 "$2" $fdrl bench --task "$3" --method Ours+QAvg --clients "$4" --seeds "$5" --backend "$6" \
    --steps "$steps" --repeats 3 "${sizes[@]}" --out "$out/$1.json" 2>&1 | quiet | grep --line-buffered -E "client-updates/s|error|does not fit"
}

curve() {  # curve METHOD LIMIT: halfcheetah, psi = 0, 5 clients, the paper's 10,000 steps a round
  timeout -k 30 "$2" $fdrl run --task halfcheetah --method "$1" --clients "$k1" --rounds "$rounds" \
    --local-steps "$round" --chunk-rounds 1 --env.backend mujoco --checkpoint-every 1 --no-progress \
    --out "$out/curve" --name "$1" > "$out/curve-$1.log" 2>&1
  echo "   $1 rc $?"
}

case $part in
  hc)
    bench halfcheetah-small "${LIMIT_BENCH:-200}" halfcheetah "$k1" "1,$seeds" mujoco,mjx
    echo "== curves (limit ${LIMIT_CURVE:-360} s each, side by side)"
    curve QAvg "${LIMIT_CURVE:-360}" &
    curve Ours+QAvg "${LIMIT_CURVE:-360}" &
    wait
    grep -h -E "round|error" "$out"/curve-*.log | quiet
    ;;
  rest)
    bench halfcheetah-large "${LIMIT_BENCH:-120}" halfcheetah "$k2" 1 mujoco,mjx
    for task in hopper walker2d ant humanoid; do bench "$task-small" "${LIMIT_BENCH:-100}" "$task" "$k1" 1 mujoco,mjx; done
    for task in hopper walker2d ant humanoid; do bench "$task-large" "${LIMIT_BENCH:-45}" "$task" "$k2" 1 mujoco; done
    ;;
  *) echo "part: got $part; allowed: hc, rest"; exit 2 ;;
esac
