#!/usr/bin/env bash
# EgoPHI end to end on the built-in assets, no downloads, no licensed data (CPU is fine):
#   synth a small egocentric dataset -> build an MJX scene and label a sequence with MJX ->
#   train a tiny EgoPHI briefly -> predict and evaluate on the test split -> pictures.
# Usage: bash scripts/demo.sh [OUT_DIR]   (default runs/demo; rerunning resumes)
set -euo pipefail
OUT="${1:-runs/demo}"
STEPS="${DEMO_STEPS:-150}"
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
bash "$here/setup_system.sh"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
mkdir -p "$OUT"
step() { printf '\n== %s\n' "$*"; }

step "1/7 built-in hands and objects"
egophi-sim info --out "$OUT/info.json"

step "2/7 synthetic dataset (3 objects x 4 sequences x 8 frames; scissors held out as OOD)"
egophi-sim synth --objects box_lid laptop cube --ood-objects scissors --sequences 4 --frames 8 \
  --out "$OUT/dataset" --label-backend mujoco --no-progress

step "3/7 MJX scene (culled to the sequence) and MJX labels of one sequence"
seq="$OUT/dataset/sequences/box_lid_0000.npz"
[ -f "$OUT/scene_box_lid/manifest.json" ] || \
  egophi-sim build-scene --object box_lid --sequence "$seq" --out "$OUT/scene_box_lid"
egophi-sim label --scene "$OUT/scene_box_lid" --sequence "$seq" --backend mjx --out "$OUT/mjx"

step "4/7 train a tiny EgoPHI ($STEPS steps)"
resume=(); [ -f "$OUT/run/checkpoint.pt" ] && resume=(--resume)
egophi-learn fit --data "$OUT/dataset" --config tiny --out "$OUT/run" --max-steps "$STEPS" \
  --batch 4 --epochs 100 --device cpu "${resume[@]}"

step "5/7 predict the test split"
egophi-learn predict --checkpoint "$OUT/run/checkpoint.pt" --dataset "$OUT/dataset" --split test \
  --out "$OUT/predict" --max-pictures 4 --device cpu

step "6/7 evaluate (paper Table 2 layout, with constant and proximity baselines)"
egophi-learn evaluate --checkpoint "$OUT/run/checkpoint.pt" --data "$OUT/dataset" --split test \
  --out "$OUT/eval_test.json" --device cpu

step "7/7 picture of the labels of one frame"
egophi-sim show --dataset "$OUT/dataset" --sequence box_lid_0000 --frame 4 --out "$OUT/show_box_lid_0000_4.png"
echo
echo "done: pictures in $OUT/predict/ and $OUT/show_box_lid_0000_4.png, metrics in $OUT/eval_test.json"
