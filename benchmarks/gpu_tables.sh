#!/usr/bin/env bash
# The paper's tables re-run for RESULTS.md's verdict tables, from the repository root on a GPU machine:
#   bash benchmarks/gpu_tables.sh PART LIMIT
# PART:
#   gym     Tables 2 to 5 on CartPole and Pendulum: 10 seeds a cell, the paper's schedule (CartPole 500 rounds
#           x 20 steps, Pendulum 60 x 100), one process per table; the cells that are Table 2's
#           configurations are copied from it (--reuse)
#   box2d   Table 2 on LunarLander and BipedalWalkerHardcore, 10 seeds, one process per task: stepped on
#           the host by gymnasium, each process's environments in HOST_WORKERS worker processes (default
#           7); a resume replays each environment's episode from its checkpoint (envs/host.py)
#   mujoco  Table 1 on halfcheetah and hopper, psi 0, 1 and 3 (one program per method and task), 5 seeds,
#           20 rounds x 10,000 steps (--scale 0.2, which keeps TD3's warm-up of 10,000) on MuJoCo C; one
#           process per method family (QAvg, FRL, AFedPG, each with its Ours+X)
#   mujoco-rest  the same on walker2d, ant and humanoid, as far as the GPU time goes
#   t1 PATTERN...  Table 1's cells matching each PATTERN (`fdrl table --only`), one process per pattern side
#           by side, on mujoco's schedule: e.g. `t1 t1-halfcheetah-qavg-obs_noise0 t1-halfcheetah-ours+qavg-obs_noise0`
#   report  `fdrl report --iqm` of every table folder, with the paired verdicts, and of all of them merged
#           into runs/tables/all (the paper's claims read table by table, experiments/verdicts.py)
# Every run is checkpointed each few rounds under runs/tables/ and resumed there by the next call of its
# part (`--resume`; finished cells are skipped), each process under `timeout LIMIT` (its SIGTERM lets a
# run finish its round and checkpoint), so a part is called again until its cells are done. What the
# report needs (no checkpoints) is packed into $OUT/tables-PART.tgz. SMALL=1 shrinks every part to a few
# rounds, 2 seeds and one method, to check the script on a CPU.
set -uo pipefail
part=${1:?part: gym, box2d, mujoco, mujoco-rest, t1 or report}
limit=${2:?LIMIT: seconds for each process of this call}
shift 2
out=${OUT:-tables-out}  # gets one file: the tarball
root=runs/tables
logs=$root/logs
mkdir -p "$out" "$logs"
fdrl=${FDRL:-fdrl}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || true
if [[ -n ${SMALL:-} ]]; then
  gym_seeds=2 mj_seeds=2 gym_scale=0.004 mj_scale=0.01 only_method=-qavg ckpt=1
else
  gym_seeds=10 mj_seeds=5 gym_scale=1 mj_scale=0.2 only_method="" ckpt=5
fi

table() {  # table N NAME LIMIT ARGS...: one `fdrl table` process, resumed where it stopped, logged
  local n=$1 name=$2 limit=$3
  shift 3
  timeout -k 180 "$limit" $fdrl table "$n" --out "$root/t$n" --no-progress "$@" >> "$logs/$name.log" 2>&1
  echo "   $name rc $? $(ls "$root/t$n"/*/summary.json 2>/dev/null | wc -l) cells finished in $root/t$n"
}

mujoco() {  # mujoco TASK...: Table 1's cells of these tasks, one process per method family
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.3  # three processes on one card
  local family task only
  for family in qavg frl afedpg; do
    [[ -n $only_method && -$family != "$only_method" ]] && continue
    only=""
    for task in "$@"; do only+="${only:+,}t1-$task-*$family-*"; done
    table 1 "t1-$family" "$limit" --only "$only" --seeds "$mj_seeds" --scale "$mj_scale" --resume \
      --checkpoint-every "$ckpt" &
  done
  wait
}

box2d() {  # box2d TASK: Table 2's cells of TASK, resumed where an earlier call stopped
  local only=$1
  [[ -n $only_method ]] && only="t2-$1-*sccd"
  table 2 "t2-$1" "$limit" --only "$only" --seeds "$gym_seeds" --scale "$gym_scale" --resume \
    --checkpoint-every "$((ckpt * 2))" --host-workers "${HOST_WORKERS:-7}"
}

case $part in
  gym)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.2  # four processes on one card
    # each table's own cells side by side; the 16 that are Table 2's configurations (Table 3's Ours+X,
    # Table 4's 50% sparsity, Table 5's 5 clients) are copied from Table 2 once it is done (--reuse)
    if [[ -n $only_method ]]; then
      own=([2]="t2-pendulum-ours+sccd" [3]="t3-pendulum-st+sccd" [4]="*pendulum-ours+sccd-sparsity0.7"
           [5]="*pendulum-ours+sccd-clients10")
      shared=([3]="t3-pendulum-ours+sccd" [4]="*pendulum-ours+sccd-sparsity0.5" [5]="*pendulum-ours+sccd-clients5")
      t2_cells=1
    else
      own=([2]="cartpole,pendulum" [3]="t3-*-st+*,t3-*-am+*" [4]="*sparsity0.7,*sparsity0.9" [5]="*clients10,*clients15")
      shared=([3]="t3-*-ours+*" [4]="*sparsity0.5" [5]="*clients5")
      t2_cells=12
    fi
    for n in 2 3 4 5; do
      table "$n" "t$n" "$limit" --only "${own[$n]}" --seeds "$gym_seeds" --scale "$gym_scale" --resume \
        --checkpoint-every "$((ckpt * 10))" &
    done
    wait
    done_t2=$(ls "$root"/t2/t2-{cartpole,pendulum}-*/summary.json 2>/dev/null | wc -l)
    if ((done_t2 < t2_cells)); then
      echo "   Table 2 has $done_t2 of its $t2_cells CartPole and Pendulum cells: the shared cells wait for it"
    else
      for n in 3 4 5; do
        table "$n" "t$n-shared" "$limit" --only "${shared[$n]}" --seeds "$gym_seeds" --scale "$gym_scale" \
          --resume --reuse "$root/t2"
      done
    fi
    ;;
  box2d)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45  # two processes on one card
    for task in lunarlander bipedalwalkerhardcore; do box2d "$task" & done
    wait
    ;;
  mujoco) mujoco halfcheetah hopper ;;
  mujoco-rest) mujoco walker2d ant humanoid ;;
  t1)
    (($#)) || { echo "t1: name at least one PATTERN of Table 1's cells"; exit 2; }
    export XLA_PYTHON_CLIENT_MEM_FRACTION=$(${PYTHON:-python3} -c "print(round(0.9 / $#, 2))")
    for pattern in "$@"; do
      table 1 "$pattern" "$limit" --only "$pattern" --seeds "$mj_seeds" --scale "$mj_scale" --resume \
        --checkpoint-every "$ckpt" &
    done
    wait
    ;;
  report)
    for dir in "$root"/t*/; do
      ls "$dir"*/summary.json > /dev/null 2>&1 || continue
      $fdrl report "$dir" --iqm > "$dir/report.log" 2>&1 || cat "$dir/report.log"
      grep -A40 "Paired comparisons" "$dir/report.md" 2>/dev/null | head -45
    done
    tables=("$root"/t*/)  # merged: Table 3's X is Table 2's run, and the claims read across tables
    if ls "$root"/t*/*/summary.json > /dev/null 2>&1; then
      $fdrl report "${tables[@]}" --out "$root/all" --iqm > "$logs/report-all.log" 2>&1 || cat "$logs/report-all.log"
      sed -n '/^## Against the paper/,$p' "$root/all/report.md" | grep -E "^### |claims?:"
    fi
    ;;
  *) echo "part: got $part; allowed: gym, box2d, mujoco, mujoco-rest, t1 PATTERN..., report"; exit 2 ;;
esac
(cd "$root" && find . -maxdepth 3 -type f \( -name "*.json" -o -name "*.jsonl" -o -name "*.md" -o -name "*.csv" \
  -o -name "*.png" -o -name "*.log" \) -print0 | tar --null -czf - -T -) > "$out/tables-$part.tgz"
