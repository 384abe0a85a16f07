#!/usr/bin/env bash
# EgoPHI end to end on the built-in assets, no downloads, no licensed data (a CPU is enough):
#   synth a small egocentric dataset (train / val / test / ood splits) -> build an MJX scene
#   culled to one sequence and label it with MJX -> train a tiny EgoPHI briefly -> predict and
#   evaluate on the test split -> pictures.
# Usage: bash scripts/demo.sh [OUT_DIR]   (default runs/demo; rerunning resumes)
# Environment: DEMO_STEPS (training steps, default 20), DEMO_WORKERS (synth processes, default 2).
# It installs nothing: missing system libraries are reported with the command that installs
# them (scripts/setup_system.sh).
set -euo pipefail
OUT="${1:-runs/demo}"
STEPS="${DEMO_STEPS:-20}"
WORKERS="${DEMO_WORKERS:-2}"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
if ! bash "$here/setup_system.sh" --check >/dev/null; then
  bash "$here/setup_system.sh" --check >&2 || true
  echo "demo: headless rendering needs the system libraries above; install them with" >&2
  echo "        bash scripts/setup_system.sh      (see its --help), then run the demo again" >&2
  exit 1
fi
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p "$OUT"
start=$SECONDS
step() { printf '\n== %s   [%d s so far]\n' "$*" "$((SECONDS - start))"; }

step "1/7 built-in hands and objects"
egophi-sim info --out "$OUT/info.json"

step "2/7 synthetic dataset: box_lid and cube x 5 sequences x 8 frames (train/val/test), scissors held out (ood)"
egophi-sim synth --objects box_lid cube --ood-objects scissors --sequences 5 --frames 8 \
  --iters 100 --out "$OUT/dataset" --label-backend cpu --workers "$WORKERS"

step "3/7 MJX scene (culled to one sequence) and MJX labels of that sequence"
seq="$OUT/dataset/sequences/box_lid_0000.npz"
[ -f "$OUT/scene_box_lid/manifest.json" ] || \
  egophi-sim build-scene --object box_lid --sequence "$seq" --out "$OUT/scene_box_lid"
egophi-sim label --scene "$OUT/scene_box_lid" --sequence "$seq" --backend mjx --out "$OUT/mjx"

step "4/7 train a tiny EgoPHI ($STEPS steps, validated on the val split)"
resume=(); [ -f "$OUT/run/checkpoint.pt" ] && resume=(--resume)
egophi-learn fit --data "$OUT/dataset" --config tiny --out "$OUT/run" --max-steps "$STEPS" \
  --batch 4 --epochs 100 --device cpu "${resume[@]}"

step "5/7 predict the test split (pictures: prediction beside ground truth)"
egophi-learn predict --checkpoint "$OUT/run/checkpoint.pt" --dataset "$OUT/dataset" --split test \
  --out "$OUT/predict" --max-pictures 4 --device cpu

step "6/7 evaluate (paper Table 2 layout, with constant and proximity baselines)"
egophi-learn evaluate --checkpoint "$OUT/run/checkpoint.pt" --data "$OUT/dataset" --split test \
  --out "$OUT/eval_test.json" --device cpu

step "7/7 picture of the labels of one frame"
egophi-sim show --dataset "$OUT/dataset" --sequence box_lid_0000 --frame 4 --out "$OUT/show_box_lid_0000_4.png"
echo
echo "done in $((SECONDS - start)) s: pictures in $OUT/predict/ and $OUT/show_box_lid_0000_4.png, metrics in $OUT/eval_test.json"
