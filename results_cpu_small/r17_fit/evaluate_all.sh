#!/bin/bash
# Evaluate every run of scripts/cpu_small.sh again: MPV-S everywhere, --fit-pose on the IRM runs.
#   DATA=<the recipe's dataset> RUNS=<its run directory> OUT=<here> bash evaluate_all.sh
# Two lanes (2 cores), one torch thread each; a finished evaluation is not redone.
set -u
DATA="${DATA:?dataset}"; RUNS="${RUNS:?run directory}"; OUT="${OUT:-.}"
export OMP_NUM_THREADS=1
job() {  # run split stride [evaluate options]
  local n=$1 s=$2 k=$3; shift 3
  [ -f "$OUT/eval_${n}_${s}.json" ] && return 0
  egophi-learn evaluate --checkpoint "$RUNS/$n/best.pt" --data "$DATA" --split "$s" --stride "$k" "$@" \
    --out "$OUT/eval_${n}_${s}.json" > "$OUT/eval_${n}_${s}.log" 2>&1
}
( job irm_s0 test 4 --fit-pose; job irm_s1 test 4 --fit-pose; job irm_s2 ood 8 --fit-pose
  for r in noirm_s0 noirm_s1 noirm_s2 abl_noroll abl_olddata; do job $r test 4 --no-proximity; done ) &
( job irm_s2 test 4 --fit-pose; job irm_s0 ood 8 --fit-pose; job irm_s1 ood 8 --fit-pose
  for r in noirm_s0 noirm_s1 noirm_s2 abl_noroll abl_olddata; do job $r ood 8 --no-proximity; done ) &
wait
