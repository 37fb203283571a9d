#!/usr/bin/env bash
# Train several push2d Fast-WAM variants side by side on one GPU (each its own process, in the background so a
# training run can outlast one device command), then collect them.
#
#   bash scripts/gpu_sweep_push2d.sh start BUDGET_MIN      # launch the variants below (setsid, logs in runs/sweep)
#   bash scripts/gpu_sweep_push2d.sh wait SECONDS DEST     # print progress until all finished or SECONDS passed;
#                                                          # copy every finished .pt/.json (an unfinished run's
#                                                          # best-so-far as NAME.partial.pt) and the logs to DEST
set -u
cd "$(dirname "$0")/.."
RUNS=runs/sweep
VARIANTS=(
  "tiny|--config tiny --batch 512 --lr 2e-3"
  "h8|--config push2d --define-config {\"num_heads\":8} --batch 512 --lr 2e-3"
)
# SWEEP_VARIANTS="name|args;name|args" replaces the list above
if [ -n "${SWEEP_VARIANTS:-}" ]; then IFS=';' read -r -a VARIANTS <<< "$SWEEP_VARIANTS"; fi
EVALS=${SWEEP_EVALS:-6}
DEMOS=${SWEEP_DEMOS:-2000}   # expert trajectories per task
case "$1" in
start)
  budget=$2; mkdir -p $RUNS
  for v in "${VARIANTS[@]}"; do
    name=${v%%|*}; args=${v#*|}
    # shellcheck disable=SC2086
    setsid nohup python scripts/train_fastwam_push2d.py --device cuda --threads 4 --budget-minutes "$budget" \
      --time-limit "$(python -c "print($budget + 1)")" --evals $EVALS --val-episodes 64 --final-episodes 256 \
      --demos-short "$DEMOS" --demos-long "$DEMOS" --no-progress $args --out $RUNS/$name.pt \
      > $RUNS/$name.log 2>&1 < /dev/null &
    echo "started $name: $args"
  done ;;
wait)
  limit=$2; dest=$3; t0=$(date +%s)
  while :; do
    done_n=0
    for v in "${VARIANTS[@]}"; do name=${v%%|*}; grep -q "^saved .*metadata" $RUNS/$name.log 2>/dev/null && done_n=$((done_n+1)); done
    [ $done_n -eq ${#VARIANTS[@]} ] && break
    [ $(( $(date +%s) - t0 )) -ge "$limit" ] && break
    sleep 20
  done
  for v in "${VARIANTS[@]}"; do
    name=${v%%|*}; echo "== $name"; grep -E "ms/step|eval step|dagger step|success|saved|Error|error" $RUNS/$name.log | tail -14
    if grep -q "^saved .*metadata" $RUNS/$name.log; then cp $RUNS/$name.pt $RUNS/$name.json "$dest"/
    elif [ -f $RUNS/$name.pt ]; then cp $RUNS/$name.pt "$dest"/$name.partial.pt; fi   # best so far, if cut off
  done
  tail -n 40 $RUNS/*.log > "$dest"/sweep.log ;;
*) echo "usage: $0 start BUDGET_MIN | wait SECONDS DEST" >&2; exit 2 ;;
esac
