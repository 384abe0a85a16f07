#!/usr/bin/env bash
# Issue 8: one reproducible GPU run — synthesize a benchmark with `egophi-sim synth`, train EgoPHI
# with and without the iterative refinement module (IRM) side by side on the one GPU, evaluate
# both on the test and OOD splits next to the constant and proximity baselines.
# Run from the repository root on the GPU machine (after `. scripts/device_setup.sh`):
#   OUT=/dir bash scripts/gpu_train.sh
# Knobs (env): SEQS (sequences per object), FRAMES, EPOCHS, BATCH, CONFIG, WORKERS (synth
# processes), OOD, DEVICE (cuda|cpu), LOADERS (DataLoader workers), PARALLEL (1: both fits at
# once), MAX_STEPS (0: no cap), RUN (where the dataset and checkpoints go).
# CPU-scale variant used for RESULTS.md when no GPU could be had:
#   DEVICE=cpu CONFIG=tiny SEQS=4 FRAMES=16 EPOCHS=100 MAX_STEPS=200 BATCH=8 WORKERS=2 \
#     LOADERS=0 PARALLEL=0 OUT=results_cpu bash scripts/gpu_train.sh
set -euo pipefail
OUT="${OUT:-runs/gpu}"
SEQS="${SEQS:-16}"; FRAMES="${FRAMES:-32}"; EPOCHS="${EPOCHS:-3}"; BATCH="${BATCH:-16}"
CONFIG="${CONFIG:-paper}"; WORKERS="${WORKERS:-14}"; OOD="${OOD:-scissors waffle_iron}"; DEVICE="${DEVICE:-cuda}"
LOADERS="${LOADERS:-4}"; PARALLEL="${PARALLEL:-1}"; MAX_STEPS="${MAX_STEPS:-0}"
RUN="${RUN:-/tmp/egophi_gpu_run}"   # dataset + checkpoints (large; stay on the machine)
mkdir -p "$OUT" "$RUN"
py() { python3 -m "$@"; }
t0=$(date +%s)
[ -f "$RUN/data/dataset.json" ] && echo "(dataset exists; synth resumes)"
echo "== synth: all built-ins, held out: $OOD; $SEQS seq/object x $FRAMES frames"
# shellcheck disable=SC2086
py egophi.sim.cli synth --ood-objects $OOD --sequences "$SEQS" --frames "$FRAMES" --seed 0 \
  --out "$RUN/data" --label-backend cpu --workers "$WORKERS" --no-progress 2>&1 | tail -3
t1=$(date +%s); echo "synth: $((t1 - t0)) s"
train() {  # $1 = run name, rest = extra fit args
  local name="$1"; shift
  py egophi.learn.cli fit --data "$RUN/data" --config "$CONFIG" --out "$RUN/$name" --epochs "$EPOCHS" \
    --batch "$BATCH" --device "$DEVICE" --workers "$LOADERS" --max-steps "$MAX_STEPS" --seed 0 "$@" >"$OUT/fit_$name.log" 2>&1
}
echo "== fit $CONFIG (with IRM and w/o IRM, concurrently), $EPOCHS epochs, batch $BATCH"
if [ "$PARALLEL" = 1 ]; then
  train irm & p1=$!
  train noirm --no-irm & p2=$!
  wait $p1; wait $p2
else
  train irm; train noirm --no-irm
fi
t2=$(date +%s); echo "fit: $((t2 - t1)) s"; tail -n 3 "$OUT"/fit_*.log
for name in irm noirm; do
  for split in test ood; do
    echo "== evaluate $name on $split"
    py egophi.learn.cli evaluate --checkpoint "$RUN/$name/checkpoint.pt" --data "$RUN/data" \
      --split "$split" --device "$DEVICE" --out "$OUT/eval_${name}_${split}.json" 2>&1 | tail -n 30
  done
done
py egophi.learn.cli predict --checkpoint "$RUN/irm/checkpoint.pt" --dataset "$RUN/data" --split test \
  --out "$RUN/pred_test" --max-pictures 2 --device "$DEVICE" >/dev/null 2>&1 || true
py egophi.learn.cli predict --checkpoint "$RUN/irm/checkpoint.pt" --dataset "$RUN/data" --split ood \
  --out "$RUN/pred_ood" --max-pictures 2 --device "$DEVICE" >/dev/null 2>&1 || true
cp "$(ls "$RUN"/pred_test/*.png | head -1)" "$OUT/pred_test.png" 2>/dev/null || true
cp "$(ls "$RUN"/pred_ood/*.png | head -1)" "$OUT/pred_ood.png" 2>/dev/null || true
python3 -c "import json;d=json.load(open('$RUN/data/dataset.json'));print({k:len(v) for k,v in d['splits'].items()})"
echo "total: $(( $(date +%s) - t0 )) s"
