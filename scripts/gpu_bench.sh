#!/usr/bin/env bash
# GPU run of `egophi-sim bench` (issue 5): one NVIDIA H100/H200, ~10 minutes.
#
# Prerequisites on the GPU machine: Python 3.12 with jax[cuda] (0.11.x) preinstalled, and the
# wheels of mujoco, mujoco-mjx, trimesh, coacd, scipy, tqdm, matplotlib installed by the lead.
# Our package is NOT pip-installed there: this script links sim/, learn/, assets/ into
# /tmp/pp/egophi/ and puts /tmp/pp on PYTHONPATH.
#
# Usage (from the repository root):   OUT=/some/dir bash scripts/gpu_bench.sh
# Writes $OUT/bench_gpu/{box_lid,waffle_iron_8k}/{bench.json,table.txt,speed_vs_error.png} and
# prints, per object: the speed/error table, the stage breakdown of the default setting
# (put_model, compile, kinematics+collision, refinement, reduction, device->host, writing,
# device MiB per 1000 frames of batch) and the summary against the targets (>= 50k frames/s at
# p99 depth error <= 0.5 mm, >= 100x C MuJoCo single thread, build + compile <= 30 s).
#
# CPU dry run with tiny sizes (what was run on the dev box):
#   OUT=/tmp/gpu_dry FRAMES=16 ERR_FRAMES=8 ERR_FRAMES_B=8 BATCHES_A=8 BATCHES_B=8 REPEATS=1 \
#     BACKENDS="mjx-cpu reference" AXES_A=refine TIMEOUT_A=1200 TIMEOUT_B=1200 \
#     PYTHON=python bash scripts/gpu_bench.sh
# Times out per step (TIMEOUT_A / TIMEOUT_B s); bench.json is rewritten after every point.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
OUT="${OUT:-$REPO/gpu_out}"
PY="${PYTHON:-python3}"
FRAMES="${FRAMES:-8192}"          # frames labelled by mjx (>= the largest batch)
ERR_FRAMES="${ERR_FRAMES:-256}"   # frames labelled by the reference and C MuJoCo (step A)
ERR_FRAMES_B="${ERR_FRAMES_B:-128}"  # step B: the reference runs ~5 frames/s on an 8k object
BATCHES_A="${BATCHES_A:-1024 256 4096 8192}"  # first = default setting
BATCHES_B="${BATCHES_B:-256 1024 2048}"  # an 8k object needs ~33 MB/frame (dense kNN)
BACKENDS="${BACKENDS:-mjx-gpu reference}"
PEERS="${PEERS:-mujoco}"  # C MuJoCo single thread: the summary's speed-up is against it
AXES_A="${AXES_A:-refine,num_near_verts,max_hull_verts}"
OBJECT_VERTS="${OBJECT_VERTS:-8000}"
HAND_VERTS="${HAND_VERTS:-778}"
REPEATS="${REPEATS:-3}"
TIMEOUT_A="${TIMEOUT_A:-330}"  # seconds per object (bench.json is written after every point,
TIMEOUT_B="${TIMEOUT_B:-230}"  # so a timed-out step still leaves its measured points)

mkdir -p /tmp/pp/egophi "$OUT/bench_gpu"
for d in sim learn assets; do ln -sfn "$REPO/$d" "/tmp/pp/egophi/$d"; done
export PYTHONPATH="/tmp/pp${PYTHONPATH:+:$PYTHONPATH}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # peak memory stats reflect what the bench used
export TF_CPP_MIN_LOG_LEVEL=2

"$PY" - <<'EOF'
import importlib.metadata as md, jax
print("jax", jax.__version__, "devices", jax.devices())
for p in ("mujoco", "mujoco-mjx", "numpy", "trimesh", "coacd"):
    try:
        print(p, md.version(p))
    except md.PackageNotFoundError:
        print(p, "MISSING")
EOF
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true

run_bench() {  # $1 = out subdir, $2 = timeout s, rest = extra args
  local sub="$1" limit="$2"; shift 2
  echo
  echo "=== $sub ==="
  set +e
  # shellcheck disable=SC2086
  timeout "$limit" "$PY" -m egophi.sim.cli bench --no-progress --breakdown \
    --frames "$FRAMES" --hand-verts "$HAND_VERTS" \
    --repeats "$REPEATS" --backends $BACKENDS --peers $PEERS --out "$OUT/bench_gpu/$sub" "$@" 2>&1 \
    | grep -v -e "import warp" -e "import mujoco_warp" -e "Using JAX default device" -e "libtpu"
  local rc=${PIPESTATUS[0]}
  set -e
  if [ "$rc" -ne 0 ]; then echo "!!! $sub: exit status $rc (124 = timeout); partial output above"; fi
}

# 1. a built-in articulated object as is (1564 vertices, concave lid gap), the full grid axes
# shellcheck disable=SC2086
run_bench box_lid "$TIMEOUT_A" --error-frames "$ERR_FRAMES" --objects box_lid --batches $BATCHES_A --axes "$AXES_A"
# 2. an ~8000-vertex object (waffle_iron midpoint-subdivided: 7836 vertices), defaults only
# shellcheck disable=SC2086
run_bench waffle_iron_8k "$TIMEOUT_B" --error-frames "$ERR_FRAMES_B" --objects waffle_iron --object-verts "$OBJECT_VERTS" \
  --batches $BATCHES_B --axes none

echo
echo "outputs under $OUT/bench_gpu/ (bench.json, table.txt, speed_vs_error.png per object)"
