#!/bin/bash
# Training cost of --randomize: nominal and randomized model2 runs of 1M transitions, back to
# back (no final balance test), so both meet the same load. Rounds: AB_ROUNDS (default "1 2").
# Results: runs/ab_{nominal,rand}_N/summary.json (train_s, compile_s, final_eval_s, wall_s).
cd "$(dirname "$0")/.." || exit 1
PY=${PYTHON:-python}
for i in ${AB_ROUNDS:-1 2}; do
  for mode in nominal rand; do
    flag=""; [ "$mode" = rand ] && flag="--randomize"
    rm -rf "runs/ab_${mode}_$i"
    timeout 900 "$PY" train.py --robot model2 --num-envs 256 $flag --total-steps 1000000 \
      --balance-seconds 0 --ckpt-dir "runs/ab_${mode}_$i" > "runs/ab_${mode}_$i.log" 2>&1
    uptime >> runs/ab_load.txt
  done
done
