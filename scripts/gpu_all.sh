#!/usr/bin/env bash
# Every GPU figure of BENCHMARKS.md and RESULTS.md in one run on one H100/H200 (<= 9 minutes).
#
# Phases (PHASES, in this order; each under its own timeout, outputs packed as soon as they exist):
#   exact  scripts/gpu_exact.py: the exact candidate grid against the approximate knn mode,
#          end to end (frames/s, first batch, fallbacks, error against the reference)
#   label  `egophi-sim bench` of mjx-gpu against C MuJoCo (one thread) and the exact float64
#          reference: box_lid and a ~8000-vertex object, two 778-vertex hands, batch sweep,
#          device memory per 1000 frames, build + put_model + compile seconds (no --breakdown
#          here: it compiles every stage of frame_stages once more; the breakdown phase runs it)
#   learn  `egophi-learn bench`: paper config in bf16, batch 8 and 32, 1000/4000-vertex objects,
#          against the per-sample baseline (samples/s, MFU, peak memory, predict latency)
#          (LABEL_SETS="box_lid waffle_iron_8k" picks which of the two); LEARN_FLAGS (default
#          --cuda-graph: batch-1 predict replayed from a CUDA graph too) adds bench flags
#   breakdown `egophi-sim bench --breakdown` of box_lid: seconds per stage of frame_stages.STAGES
#   warm   build + put_model + compile of box_lid twice, with JAX's persistent compilation cache:
#          cold, then warm (what a second `label` / `synth` of the same object gets)
#   warp   scripts/warp_broad_phase.py: MuJoCo Warp (MJX impl="warp") against MJX-JAX as the knn
#          mode's broad phase, frames/s and misses against the reference (warp-lang carried
#          in parts, .wp*/part*, over earlier calls on the same warm machine)
#   balance `egophi-sim bench-balance`: the equilibrium QP (docs/EQUILIBRIUM.md) at batch 4096 and
#          16384, frames/s and residuals (no cvxpy reference there: it is not on the image)
#   train  synth a dataset on the machine's cores, fit the paper config for TRAIN_S seconds,
#          evaluate on test and OOD beside both baselines, plot the loss curves. It fills one
#          call by itself: 8 objects x 10 x 64 = 5120 frames at 224 px (synth's workers label
#          their own sequences with C MuJoCo; TRAIN_SEQS is sequences PER OBJECT: 80 made 640
#          sequences, 410 s of synth on an H200's 16 cores, 2026-12-23), T_SYNTH 300 s + fit
#          TRAIN_S (120) s + two evaluations of T_EVAL (90) s each (30 s did not finish on an
#          H200, 42 s did on an H100; each prints where its time went);
#          with DEADLINE_S (seconds since the script's start) the fit gets whatever is left;
#          TRAIN_FLAGS adds fit flags (TRAIN_FLAGS=small: the CPU recipe's changes); TRAIN_STEPS
#          stops at that many steps (and the schedule runs over them), the seconds staying a cap;
#          a second call
#          on the same warm machine reuses the dataset and resumes the run for fit's share more
#
# On the bare device machine (no network), from the repository root, with the wheels of
# mujoco-core, mujoco-mjx, trimesh, rtree and coacd carried in .whl/:
#   OUT=/some/dir bash scripts/gpu_all.sh
# CPU dry run with tiny sizes (what the dev box runs before a GPU call):
#   DRY=1 OUT=/tmp/gpu_dry bash scripts/gpu_all.sh
# Writes $OUT/summary.txt (the compact table), $OUT/gpu_all.tgz (every JSON, table, PNG and log,
# repacked after each phase) and the main PNGs beside them.
set -uo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
OUT="${OUT:-$REPO/gpu_out}"
WORK="${WORK:-/tmp/gpu_all}"
PHASES="${PHASES:-label learn balance train}"
DRY="${DRY:-0}"
# shellcheck disable=SC1091
. scripts/gpu_env.sh

if [ "$DRY" = 1 ]; then  # tiny sizes: checks the plumbing on a CPU in a few minutes
  : "${LABEL_FRAMES:=16}" "${LABEL_ERR:=8}" "${LABEL_ERR_8K:=8}" "${LABEL_BATCHES:=8 16}" "${LABEL_8K_BATCHES:=8}"
  : "${LABEL_BACKENDS:=mjx-cpu cpu reference}" "${LEARN_CONFIG:=tiny}" "${LEARN_BATCH:=2}"
  : "${LEARN_VERTS:=300}" "${LEARN_DEVICE:=cpu}" "${TRAIN_CONFIG:=tiny}" "${TRAIN_SEQS:=3}"
  : "${TRAIN_FRAMES:=4}" "${TRAIN_S:=30}" "${TRAIN_DEVICE:=cpu}" "${TRAIN_BATCH:=2}"
  : "${TRAIN_OBJECTS:=cube box_lid}" "${TRAIN_OOD:=scissors}" "${SYNTH_WORKERS:=2}"
  : "${TRAIN_IMAGE:=64}" "${BALANCE_BATCHES:=64}" "${HAND_VERTS:=634}" "${OBJECT_8K:=2000}"
  : "${BREAKDOWN_BATCH:=8}" "${BREAKDOWN_BACKEND:=mjx-cpu}" "${WARM_BATCH:=8}"
  : "${EXACT_FRAMES:=8}" "${EXACT_BATCHES:=8}" "${EXACT_DEVICE:=cpu}" "${EXACT_OBJECTS:=cube}"
fi
LABEL_FRAMES="${LABEL_FRAMES:-16384}"; LABEL_ERR="${LABEL_ERR:-256}"; LABEL_ERR_8K="${LABEL_ERR_8K:-128}"
LABEL_BATCHES="${LABEL_BATCHES:-4096 256 1024 8192 16384}"; LABEL_8K_BATCHES="${LABEL_8K_BATCHES:-1024 256 4096}"
LABEL_BACKENDS="${LABEL_BACKENDS:-mjx-gpu cpu reference}"; LABEL_PEERS="${LABEL_PEERS:-mujoco}"; HAND_VERTS="${HAND_VERTS:-778}"
OBJECT_8K="${OBJECT_8K:-8000}"; LEARN_CONFIG="${LEARN_CONFIG:-paper}"; LEARN_BATCH="${LEARN_BATCH:-8 32}"
LEARN_VERTS="${LEARN_VERTS:-1000 4000}"; LEARN_DEVICE="${LEARN_DEVICE:-cuda}"
TRAIN_CONFIG="${TRAIN_CONFIG:-paper}"; TRAIN_SEQS="${TRAIN_SEQS:-10}"; TRAIN_FRAMES="${TRAIN_FRAMES:-64}"
TRAIN_S="${TRAIN_S:-120}"; TRAIN_DEVICE="${TRAIN_DEVICE:-cuda}"; TRAIN_BATCH="${TRAIN_BATCH:-8}"  # 32 ran out of an H100's 80 GB
TRAIN_OBJECTS="${TRAIN_OBJECTS:-}"; TRAIN_OOD="${TRAIN_OOD:-scissors waffle_iron}"
SYNTH_WORKERS="${SYNTH_WORKERS:-15}"; TRAIN_IMAGE="${TRAIN_IMAGE:-224}"
# Extra fit flags. Empty: fit's defaults (the 2026-12-23 H100 run). TRAIN_FLAGS=small gives the
# CPU `small` recipe's objective, priors and schedule on the paper network (issue 17, RESULTS.md)
TRAIN_FLAGS="${TRAIN_FLAGS:-}"
if [ "$TRAIN_FLAGS" = small ]; then
  TRAIN_FLAGS="--lr 3e-4 --warmup-steps 50 --schedule cosine --augment-roll 30 --set contact_bce=plain,pos_weight=2.0,w_vcb=0.0,w_contact_reg=0.0,w_smooth=0.1,force_loss=rel_l1,w_force_mag_reg=0.0,contact_prior=true,force_prior=true,rot_prior=true,box_anchor=true,pose_head_init_std=0.03,object_force_prior=vertex"
fi
T_LABEL="${T_LABEL:-210}"; T_LABEL_8K="${T_LABEL_8K:-110}"; T_LEARN="${T_LEARN:-130}"
T_SYNTH="${T_SYNTH:-300}"; T_EVAL="${T_EVAL:-90}"; EVAL_STRIDE="${EVAL_STRIDE:-8}"

SUMMARY="$WORK/summary.txt"
: >"$SUMMARY"
note() { echo "$*" | tee -a "$SUMMARY"; }
pack() {  # everything so far into one archive (atomic), the summary and main pictures beside it
  tar czf "$OUT/.gpu_all.tgz.tmp" --exclude='*.pt' --exclude=jaxcache -C "$WORK" . 2>/dev/null && mv "$OUT/.gpu_all.tgz.tmp" "$OUT/gpu_all.tgz"
  cp "$SUMMARY" "$OUT/summary.txt"
  for f in "$WORK"/label/box_lid/speed_vs_error.png "$WORK"/train/curves.png; do
    [ -f "$f" ] && cp "$f" "$OUT/$(basename "$(dirname "$f")")_$(basename "$f")"
  done
  true
}

note "# gpu_all.sh, $(date -u +%FT%TZ), host $(hostname), DRY=$DRY"
command -v nvidia-smi >/dev/null && note "$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader)"
"$PY" - <<'EOF' 2>&1 | tee -a "$SUMMARY"
import importlib.metadata as md
import jax
print("jax", jax.__version__, "devices", jax.devices())
for p in ("mujoco-core", "mujoco", "mujoco-mjx", "numpy", "trimesh", "rtree", "coacd", "torch", "timm"):
    try:
        print(" ", p, md.version(p))
    except md.PackageNotFoundError:
        pass
EOF
pack

for phase in $PHASES; do
  t0=$(date +%s)
  note ""
  note "## phase $phase (t = $((t0 - t_start)) s)"
  case "$phase" in
  label)
    for spec in "box_lid|$T_LABEL|$LABEL_BATCHES|$LABEL_ERR|" \
                "waffle_iron_8k|$T_LABEL_8K|$LABEL_8K_BATCHES|$LABEL_ERR_8K|--object-verts $OBJECT_8K"; do
      IFS='|' read -r sub lim batches err extra <<<"$spec"
      case " ${LABEL_SETS:-box_lid waffle_iron_8k} " in *" $sub "*) ;; *) continue ;; esac
      obj="${sub%_8k}"
      # shellcheck disable=SC2086
      limited "$lim" "$PY" -m egophi.sim.cli bench ${NOPROG---no-progress} --objects "$obj" $extra \
        --frames "$LABEL_FRAMES" --error-frames "$err" --hand-verts "$HAND_VERTS" --repeats "${LABEL_REPEATS:-3}" \
        --batches $batches --axes none --backends $LABEL_BACKENDS --peers $LABEL_PEERS --out "$WORK/label/$sub" \
        --compile-cache "$WORK/jaxcache" \
        2>&1 | quiet | tee "$WORK/label_$sub.log" | tail -n 40
      [ -f "$WORK/label/$sub/table.txt" ] && { note "### $sub"; cat "$WORK/label/$sub/table.txt" >>"$SUMMARY"; }
      pack
    done
    ;;
  learn)
    mkdir -p "$WORK/learn"
    # shellcheck disable=SC2086
    limited "$T_LEARN" "$PY" -m egophi.learn.cli bench --config "$LEARN_CONFIG" --device "$LEARN_DEVICE" \
      --batch $LEARN_BATCH --object-verts $LEARN_VERTS --steps 5 --warmup 2 --predict-steps 10 \
      ${LEARN_FLAGS---cuda-graph} --out "$WORK/learn/bench.json" 2>&1 | tee "$WORK/learn.log" | tail -n 30
    [ -f "$WORK/learn/bench.json" ] && "$PY" -c "import json,sys; from egophi.learn.commands.bench import format_table; print(format_table(json.load(open(sys.argv[1]))))" "$WORK/learn/bench.json" | tee -a "$SUMMARY"
    ;;
  exact)
    # exact candidate grid against the approximate knn mode, end to end (compute_labels)
    mkdir -p "$WORK/exact"
    # shellcheck disable=SC2086
    limited "${T_EXACT:-240}" "$PY" scripts/gpu_exact.py --out "$WORK/exact" \
      --objects ${EXACT_OBJECTS:-box_lid zoo:cad_link} --frames "${EXACT_FRAMES:-16384}" \
      --batches ${EXACT_BATCHES:-1024 4096} --check 64 --device "${EXACT_DEVICE:-gpu}" \
      2>&1 | quiet | tee "$WORK/exact.log" | tee -a "$SUMMARY" | tail -n 12
    ;;
  breakdown)
    # seconds per stage of frame_stages.STAGES (what compute_labels runs), box_lid, one batch
    mkdir -p "$WORK/breakdown"
    limited "${T_BREAKDOWN:-150}" "$PY" -m egophi.sim.cli bench ${NOPROG---no-progress} --objects box_lid \
      --frames "${BREAKDOWN_BATCH:-4096}" --error-frames 16 --hand-verts "$HAND_VERTS" --repeats 1 \
      --batches "${BREAKDOWN_BATCH:-4096}" --axes none --backends "${BREAKDOWN_BACKEND:-mjx-gpu}" \
      --breakdown --compile-cache "$WORK/jaxcache" --out "$WORK/breakdown" 2>&1 | quiet | tee "$WORK/breakdown.log" | tail -n 30 \
      | tee -a "$SUMMARY"
    ;;
  warm)
    for run in cold warm; do
      note "### start-up, $run (--compile-cache)"
      limited "${T_WARM:-120}" "$PY" -m egophi.sim.cli bench --no-progress --objects box_lid \
        --frames "${WARM_BATCH:-1024}" --error-frames 16 --hand-verts "$HAND_VERTS" --repeats 1 \
        --batches "${WARM_BATCH:-1024}" --axes none --backends "${BREAKDOWN_BACKEND:-mjx-gpu}" \
        --compile-cache "$WORK/jaxcache" --out "$WORK/warm_$run" 2>&1 | quiet | tail -n 6 \
        | tee -a "$SUMMARY"
    done
    ;;
  warp)
    # MuJoCo Warp against MJX-JAX as the knn mode's broad phase (scripts/warp_broad_phase.py).
    # warp-lang is too big for one call's carry: its GPU files (no CPU compiler, no examples)
    # travel as an xz tar split in parts over earlier calls on the same machine (.wp*/part*).
    if ! "$PY" -c "import warp" 2>/dev/null; then
      if ls .wp*/part* >/dev/null 2>&1; then
        cat $(ls .wp*/part* | sort) | xz -d | tar -x -C /tmp/site && note "warp-lang unpacked from $(ls .wp*/part* | wc -l) parts"
      else
        note "!!! no warp-lang here (.wp*/part* not carried)"
      fi
    fi
    for wobj in ${WARP_OBJECTS:-box_lid zoo:cad_link}; do  # cad_link: where MJX-JAX misses on CPU
      wd="$WORK/warp/${wobj#zoo:}"; mkdir -p "$wd"
      # shellcheck disable=SC2086
      limited "${T_WARP:-150}" "$PY" scripts/warp_broad_phase.py --out "$wd" \
        --object "$wobj" --frames "${WARP_FRAMES:-4096}" \
        --batches ${WARP_BATCHES:-256 1024 4096} --check "${WARP_CHECK:-64}" 2>&1 \
        | grep -v -e "^Module " -e "^   " | tee "$WORK/warp_${wobj#zoo:}.log" | tee -a "$SUMMARY" | tail -n 12
      pack
    done
    ;;
  balance)
    mkdir -p "$WORK/balance"
    for b in ${BALANCE_BATCHES:-4096 16384}; do
      limited "${T_BALANCE:-60}" "$PY" -m egophi.sim.cli bench-balance --batch "$b" --reference 0 \
        --json "$WORK/balance/bench_$b.json" 2>&1 | tail -n 12 | tee -a "$SUMMARY"
    done
    ;;
  train)
    D="$WORK/train"; mkdir -p "$D"
    objs=(); [ -n "$TRAIN_OBJECTS" ] && read -r -a objs <<<"$TRAIN_OBJECTS"
    # shellcheck disable=SC2086
    limited "$T_SYNTH" "$PY" -m egophi.sim.cli synth ${objs:+--objects "${objs[@]}"} --ood-objects $TRAIN_OOD \
      --sequences "$TRAIN_SEQS" --frames "$TRAIN_FRAMES" --image-size "$TRAIN_IMAGE" "$TRAIN_IMAGE" \
      --out /tmp/gpu_all_data --label-backend cpu --workers "$SYNTH_WORKERS" --no-progress \
      2>&1 | tail -n 3 | tee -a "$SUMMARY"
    if [ -f /tmp/gpu_all_data/dataset.json ]; then
      "$PY" -c "import json;d=json.load(open('/tmp/gpu_all_data/dataset.json'));print('splits (sequences):',{k:len(v) for k,v in d['splits'].items()})" | tee -a "$SUMMARY"
      fit_s="$TRAIN_S"
      if [ -n "${DEADLINE_S:-}" ]; then  # fill the call: what is left after the evaluations
        left=$(( DEADLINE_S - ($(date +%s) - t_start) - 2 * T_EVAL - 40 ))
        [ "$left" -gt "$fit_s" ] && fit_s="$left"
      fi
      # A run left by an earlier call on the same warm machine is resumed for fit_s more seconds
      # (--max-seconds counts the training time of all its calls).
      resume=(); done_s=0
      if [ -f "$D/run/checkpoint.pt" ]; then
        done_s=$("$PY" -c "import sys; from egophi.learn.train.checkpoint import load_checkpoint; print(int(load_checkpoint(sys.argv[1])['state']['elapsed_s']))" "$D/run/checkpoint.pt" 2>/dev/null) \
          || { note "!!! $D/run/checkpoint.pt is unreadable: fit says why below"; done_s=0; }
        resume=(--resume)
      fi
      note "fit for $fit_s s${resume:+ (resuming a run that trained $done_s s)}"
      limited "$((fit_s + 60))" "$PY" -m egophi.learn.cli fit --data /tmp/gpu_all_data --config "$TRAIN_CONFIG" \
        --out "$D/run" "${resume[@]}" --epochs 1000 --max-seconds "$((done_s + fit_s))" ${TRAIN_STEPS:+--max-steps "$TRAIN_STEPS"} --batch "$TRAIN_BATCH" \
        --device "$TRAIN_DEVICE" --workers 8 --seed 0 $TRAIN_FLAGS >"$D/fit.log" 2>&1
      tail -n 3 "$D/fit.log" | tee -a "$SUMMARY"
      limited 60 "$PY" -m egophi.learn.cli plot --run "$D/run" --out "$D/curves.png" 2>&1 | tail -n 2
      pack
      for split in test ood; do
        # every EVAL_STRIDE-th frame: the full splits did not finish in 45 s (H100, 2026-12-23)
        limited "$T_EVAL" "$PY" -m egophi.learn.cli evaluate --checkpoint "$D/run/checkpoint.pt" \
          --data /tmp/gpu_all_data --split "$split" --stride "$EVAL_STRIDE" --device "$TRAIN_DEVICE" \
          --workers 4 --out "$D/eval_$split.json" 2>&1 | tail -n 12 | tee -a "$SUMMARY"
        pack  # each evaluation comes back even if the call is cut off after it
      done
    fi
    ;;
  *) note "unknown phase $phase" ;;
  esac
  note "phase $phase: $(( $(date +%s) - t0 )) s"
  pack
done
note ""
note "total: $(( $(date +%s) - t_start )) s"
pack
