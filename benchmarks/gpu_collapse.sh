#!/usr/bin/env bash
# Ours+X against X on the MuJoCo tasks (RESULTS.md, "ST and AM on halfcheetah and hopper"), from the
# repository root on a GPU machine:
#   bash benchmarks/gpu_collapse.sh PART LIMIT [TASK]
# PART:
#   diagnose  one piece changed at a time, under AM's raw step: QAvg, ST+QAvg, AM+QAvg, Ours+QAvg, and
#             Ours+QAvg without drop/grow, with the mean over holders, with a tenth of AM's step size, with
#             the literal L1 and with the auxiliary model aggregated; 5 clients x 2 seeds, DROUNDS rounds; every
#             diagnostic on (nine processes: a part for several calls)
#   screen    the step AM takes: Ours+QAvg with the normalized step at a tenth of the learning rate on
#             halfcheetah and hopper, at the learning rate on halfcheetah, and hopper's QAvg beside them
#             (halfcheetah's QAvg is diagnose's); 5 clients x 2 seeds, DROUNDS rounds, every diagnostic on
#   ablate    the Pendulum and CartPole grids of RESULTS.md (experiments/grids/ablate*.toml: QAvg, ST+,
#             AM+ and Ours+QAvg, 10 seeds), one process per cell, then `fdrl report` of each grid
#   verdict   TASK: QAvg, ST+QAvg, AM+QAvg, Ours+QAvg on the paper's setting (5 clients x 5 seeds,
#             psi = 0, 10,000 local steps a round, ROUNDS rounds), then `fdrl report` with the verdicts
#   order     TASK: Ours+QAvg in each update order (insert-first, sample-first: docs/design.md, "Physics
#             beside the update") on verdict's setting, then `fdrl report`: whether the order changes learning
#   bench     Ours+QAvg's client-updates/s against the code of BASE (a folder holding another checkout's
#             fdrl_jax, envs and experiments, e.g. `git archive REV fdrl_jax envs experiments | tar -x -C
#             .base`), alternated three times, at K = 5 (BENCH_SEEDS=1,5 adds 5 x 5 seeds)
# All runs of a part go side by side on the card, each under `timeout LIMIT` (its SIGTERM lets a run
# finish its round and checkpoint), and resume from runs/collapse/ where an earlier call left them, so a
# part is run again until its runs finish. What the report needs is packed into $OUT/collapse-PART.tgz.
# SMALL=1 shrinks every size, to check the script on a CPU.
set -uo pipefail
part=${1:?part: diagnose, screen, ablate, verdict TASK, order TASK or bench}
limit=${2:?LIMIT: seconds for each run of this call}
task=${3:-halfcheetah}
out=${OUT:-collapse-out}  # gets one file: the tarball
root=runs/collapse
logs=$root/logs-$part-$task
mkdir -p "$out" "$logs"
fdrl=${FDRL:-fdrl}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || true
if [[ -n ${SMALL:-} ]]; then
  sizes=(--td3.hidden 16 --td3.batch-size 8 --td3.warmup-steps 100) bench_sizes=(--hidden 16 --batch-size 8)
  steps=200 seeds=2 vseeds=2 rounds=${ROUNDS:-3} drounds=3 bench_steps=5
else
  sizes=() bench_sizes=() steps=10000 seeds=2 vseeds=5 rounds=${ROUNDS:-20} drounds=${DROUNDS:-14} bench_steps=200
fi

one() {  # one NAME SEEDS ROUNDS ARGS...: a run of $task on MuJoCo C, resumed where it stopped
  local name=$1 n=$2 r=$3 resume=() logs=$root/logs-$part-$task
  shift 3
  mkdir -p "$logs"
  [[ -d $root/$part-$task/$name ]] && resume=(--resume)
  timeout -k 180 "$limit" $fdrl run --task "$task" --clients 5 --seeds "$n" --rounds "$r" --local-steps "$steps" \
    --chunk-rounds 1 --checkpoint-every 5 --env.backend mujoco --no-progress "${sizes[@]}" "$@" "${resume[@]}" \
    --out "$root/$part-$task" --name "$name" >> "$logs/$name.log" 2>&1
  echo "   $name rc $? $(grep -c . "$root/$part-$task/$name/metrics.jsonl" 2>/dev/null) rows"
}

pack() {  # the runs' records (no checkpoints), the logs and the reports, in one file
  (cd "$root" && find "$part"-* "logs-$part"-* -maxdepth 2 2>/dev/null -type f \( -name "*.json" -o -name "*.jsonl" \
    -o -name "*.md" -o -name "*.csv" -o -name "*.png" -o -name "*.log" \) -print0 \
    | tar --null -czf - -T -) > "$out/collapse-$part.tgz"
}

case $part in
  diagnose)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.1  # nine processes on one card
    d=(--diagnose-returns --aux.step raw)  # the step the diagnosis found growing with Q (RESULTS.md)
    one QAvg "$seeds" "$drounds" --method QAvg "${d[@]}" &
    one ST+QAvg "$seeds" "$drounds" --method ST+QAvg "${d[@]}" &
    one AM+QAvg "$seeds" "$drounds" --method AM+QAvg "${d[@]}" &
    one Ours+QAvg "$seeds" "$drounds" --method Ours+QAvg "${d[@]}" &
    one Ours+QAvg-no-drop-grow "$seeds" "$drounds" --method Ours+QAvg --sparse.drop-fraction 0 "${d[@]}" &
    one Ours+QAvg-holders "$seeds" "$drounds" --method Ours+QAvg --sparse.average holders "${d[@]}" &
    one Ours+QAvg-step-tenth "$seeds" "$drounds" --method Ours+QAvg --aux.step-size 3e-6 "${d[@]}" &
    one Ours+QAvg-literal-l1 "$seeds" "$drounds" --method Ours+QAvg --aux.l1 literal "${d[@]}" &
    one Ours+QAvg-shared-aux "$seeds" "$drounds" --method Ours+QAvg --aux.share aggregate "${d[@]}" &
    wait
    ;;
  screen)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.2  # four processes on one card
    d=(--diagnose-returns)
    for task in halfcheetah hopper; do
      one Ours+QAvg-normalized-tenth "$seeds" "$drounds" --method Ours+QAvg --aux.step normalized \
        --aux.step-size 3e-5 "${d[@]}" &
    done
    task=halfcheetah
    one Ours+QAvg-normalized "$seeds" "$drounds" --method Ours+QAvg --aux.step normalized "${d[@]}" &
    task=hopper
    one QAvg "$seeds" "$drounds" --method QAvg "${d[@]}" &
    wait
    ;;
  ablate)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.1  # eight processes on one card
    for grid in ablate ablate_cartpole; do
      file=experiments/grids/$grid.toml
      if [[ -n ${SMALL:-} ]]; then  # the same cells, two rounds of a few steps
        file=$root/$grid-small.toml
        sed 's/^seeds = .*/seeds = 2\nrounds = 2\nlocal_steps = 20\n"td3.hidden" = 16\n"td3.warmup_steps" = 10/' \
          "experiments/grids/$grid.toml" > "$file"
      fi
      prefix=$(sed -n 's/^name = "\(.*\)"/\1/p' "$file")-$(sed -n 's/^task = "\(.*\)"/\1/p' "$file")
      for m in qavg st+qavg am+qavg ours+qavg; do
        timeout -k 120 "$limit" $fdrl grid "$file" --only "$prefix-$m" --out "$root/ablate-$grid" --resume \
          --checkpoint-every 10 --no-progress >> "$logs/$grid-$m.log" 2>&1 &
      done
    done
    wait
    ;;
  verdict)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.22  # four processes on one card
    for m in QAvg ST+QAvg AM+QAvg Ours+QAvg; do one "$m" "$vseeds" "$rounds" --method "$m" & done
    wait
    ;;
  order)
    export XLA_PYTHON_CLIENT_MEM_FRACTION=0.45  # two processes on one card
    for o in insert-first sample-first; do
      one "Ours+QAvg-$o" "$vseeds" "$rounds" --method Ours+QAvg --td3.update-order "$o" &
    done
    wait
    ;;
  bench)
    base=${BASE:?BASE: a folder with the other checkout}
    for i in 1 2 3; do
      for code in "$base" .; do  # python3 -m imports from the working directory first
        (cd "$code" && timeout -k 10 "$limit" ${PYTHON:-python3} -m experiments.cli bench --task "$task" --clients 5 \
          --seeds "${BENCH_SEEDS:-1}" --steps "$bench_steps" --repeats 5 --backend mujoco "${bench_sizes[@]}" 2>&1) \
          | grep --line-buffered "client-updates/s (" | sed "s|^|$([[ $code == . ]] && echo new || echo base) $i |" \
          | tee -a "$logs/bench.log"
      done
    done
    ;;
  *) echo "part: got $part; allowed: diagnose, screen, ablate, verdict TASK, order TASK, bench"; exit 2 ;;
esac
for dir in "$root/$part"-*/; do  # a report holds one run per cell: the verdicts' parts
  [[ $part == verdict || $part == ablate || $part == order ]] || break
  ls "$dir"*/summary.json > /dev/null 2>&1 || continue
  $fdrl report "$dir" --iqm > "$dir/report.log" 2>&1 || cat "$dir/report.log"
  grep -A30 -i "comparisons\|verdict" "$dir/report.md" 2>/dev/null | head -40
done
pack
