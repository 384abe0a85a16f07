#!/usr/bin/env bash
# Issue 17: the CPU recipe of RESULTS.md. Synthesizes the benchmark with `egophi-sim synth`
# (all 8 built-in objects, scissors and waffle_iron held out as OOD, 128 px), trains the
# `small` config with IRM for every seed and without IRM (ablation), all runs side by side with
# one torch thread each, evaluates each run on test and OOD beside the constant and proximity
# baselines (and the oracle: proximity under the ground-truth pose), plots the curves and
# writes a mean +- std table over seeds.
#   OUT=results_cpu_small bash scripts/cpu_small.sh
# Knobs (env): RUN (dataset + checkpoints), SEQS, FRAMES, SYNTH_WORKERS, SEEDS, NOIRM_SEEDS,
# TRAIN_S (training seconds per run), MAX_STEPS, BATCH, LR, WARMUP, VAL_EVERY, VAL_STRIDE, STRIDE
# (evaluate every STRIDE-th test frame), OOD_STRIDE, DEVICE (cpu; cuda runs the same recipe on
# a GPU), NICE, ABLATIONS (1: also the loss/prior
# ablation runs), PHASES (default "synth fit eval"; e.g. PHASES=eval to evaluate finished runs),
# DATA (default $RUN/data), JOBS (evaluations at once, default 6), ROLL (camera-roll augmentation,
# degrees, default 30), PARALLEL (fits at once, default 4; the rest wait for a slot), ABL_RUNS
# (which ablations ABLATIONS=1 runs: abl_noroll abl_reference abl_no_priors; default abl_noroll).
set -euo pipefail
OUT="${OUT:-results_cpu_small}"; RUN="${RUN:-/tmp/egophi_cpu_small}"
SEQS="${SEQS:-24}"; FRAMES="${FRAMES:-12}"; SYNTH_WORKERS="${SYNTH_WORKERS:-2}"
ROLL="${ROLL:-30}"; PARALLEL="${PARALLEL:-4}"; ABL_RUNS="${ABL_RUNS:-abl_noroll}"
SEEDS="${SEEDS:-0 1 2}"; NOIRM_SEEDS="${NOIRM_SEEDS:-0 1 2}"
TRAIN_S="${TRAIN_S:-1800}"; MAX_STEPS="${MAX_STEPS:-0}"; BATCH="${BATCH:-4}"; LR="${LR:-1e-3}"
WARMUP="${WARMUP:-20}"; VAL_EVERY="${VAL_EVERY:-100}"; VAL_STRIDE="${VAL_STRIDE:-8}"; STRIDE="${STRIDE:-4}"; NICE="${NICE:-5}"
ABLATIONS="${ABLATIONS:-1}"; OOD_STRIDE="${OOD_STRIDE:-8}"; PHASES="${PHASES:-synth fit eval}"
DATA="${DATA:-$RUN/data}"; DEVICE="${DEVICE:-cpu}"
mkdir -p "$OUT" "$RUN"
py() { nice -n "$NICE" python3 -m "$@"; }
t0=$(date +%s)
has() { case " $PHASES " in *" $1 "*) return 0;; esac; return 1; }
if has synth; then
echo "== synth: $SEQS seq/object x $FRAMES frames, 128 px (finished sequences are kept)"
py egophi.sim.cli synth --ood-objects scissors waffle_iron --sequences "$SEQS" --frames "$FRAMES" \
  --seed 0 --image-size 128 128 --out "$DATA" --label-backend cpu --workers "$SYNTH_WORKERS" \
  --no-progress 2>&1 | tail -2
echo "synth: $(( $(date +%s) - t0 )) s"
fi
fit() {  # $1 = run name, $2 = seed, rest = extra fit args
  local name="$1" seed="$2"; shift 2
  [ -f "$RUN/$name/checkpoint.pt" ] && set -- --resume "$@"
  py egophi.learn.cli fit --data "$DATA" --config small --out "$RUN/$name" --epochs 1000 \
    --max-seconds "$TRAIN_S" --max-steps "$MAX_STEPS" --batch "$BATCH" --lr "$LR" \
    --warmup-steps "$WARMUP" --schedule cosine --val-every "$VAL_EVERY" --val-stride "$VAL_STRIDE" --threads 1 --device "$DEVICE" --seed "$seed" \
    --augment-roll "$ROLL" "$@" >"$OUT/fit_$name.log" 2>&1
}
runs=()
for s in $SEEDS; do runs+=("irm_s$s"); done
for s in $NOIRM_SEEDS; do runs+=("noirm_s$s"); done
[ "$ABLATIONS" = 1 ] && runs+=($ABL_RUNS)
fit_slot() { while [ "$(jobs -rp | wc -l)" -ge "$PARALLEL" ]; do sleep 5; done; }
if has fit; then
echo "== fit ${runs[*]}: small config, ${TRAIN_S} s each, $PARALLEL at a time"
for name in "${runs[@]}"; do
  fit_slot
  case "$name" in
    irm_s*) fit "$name" "${name#irm_s}" & ;;
    noirm_s*) fit "$name" "${name#noirm_s}" --no-irm & ;;
    abl_noroll) fit "$name" 0 --augment-roll 0 & ;;  # the last --augment-roll wins
    # The reference objective (balanced BCE + VCB + regularizer, contact-weighted MSE on
    # max-normalized sigmoid magnitudes, no priors), and the priors alone switched off.
    abl_reference) fit "$name" 0 --set "contact_bce=balanced,w_vcb=0.8,w_contact_reg=0.8,w_smooth=1.0,force_loss=mse,w_force_mag_reg=0.5,contact_prior=false,force_prior=false" & ;;
    abl_no_priors) fit "$name" 0 --set "contact_prior=false,force_prior=false" & ;;
    *) echo "unknown run $name" >&2; exit 2 ;;
  esac
  sleep 1
done
wait
echo "fit: $(( $(date +%s) - t0 )) s"; tail -qn 1 "$OUT"/fit_*.log
fi
if has eval; then
echo "== evaluate (test every ${STRIDE}th frame, ood every ${OOD_STRIDE}th)"
stride() { [ "$1" = ood ] && echo "$OOD_STRIDE" || echo "$STRIDE"; }
slot() { while [ "$(jobs -rp | wc -l)" -ge "${JOBS:-6}" ]; do sleep 2; done; }
for split in test ood; do  # the baselines, proximity under the ground-truth pose (= oracle), once
  slot; py egophi.learn.cli evaluate --data "$DATA" --split "$split" --stride "$(stride $split)" \
    --device "$DEVICE" --out "$OUT/eval_baselines_$split.json" >"$OUT/eval_baselines_$split.log" 2>&1 &
done
for name in "${runs[@]}"; do
  prox=(--no-proximity); case "$name" in irm_*) prox=(--no-oracle);; esac  # proximity: IRM runs
  ckpt="$RUN/$name/best.pt"; [ -f "$ckpt" ] || ckpt="$RUN/$name/checkpoint.pt"
  for split in test ood; do
    slot; py egophi.learn.cli evaluate --checkpoint "$ckpt" --data "$DATA" --split "$split" \
      --stride "$(stride $split)" --device "$DEVICE" "${prox[@]}" --out "$OUT/eval_${name}_$split.json" \
      >"$OUT/eval_${name}_$split.log" 2>&1 &
  done
  py egophi.learn.cli plot --run "$RUN/$name" --out "$OUT/curves_$name.png" >/dev/null 2>&1 || true
done
wait
python3 scripts/summarize_runs.py "$OUT" | tee "$OUT/summary.md"
fi
echo "total: $(( $(date +%s) - t0 )) s"
