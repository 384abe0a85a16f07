#!/usr/bin/env bash
# The exact label engine against the labellers a user would write, on one GPU (issue 30), <= 8 min.
#
# ONE `egophi-sim bench` process labels, with every backend on the same frames: mjx-gpu (batches
# BATCHES), cpu (every core), the float64 reference and the peers (`--peers` with no names:
# C MuJoCo, one thread; jax-brute, the plain brute-force JAX kernel, on the GPU; Open3D and
# libigl only where they import, and they are not on the GPU image: a one-line note, no row):
#   1. the adversarial bench frames of box_lid with two 778-vertex hands (FRAMES frames);
#   2. a synth dataset of box_lid generated here first (SYNTH_SEQS x SYNTH_FRAMES frames,
#      repeated cyclically to FRAMES; the rows say how many are distinct);
#   3. the converted ARCTIC fixture (MANO-fixture hands on the fixture's two-part box).
# reference, cpu and the CPU peers (mujoco) label the first ERR frames of each set (the error
# frames); mjx-gpu and jax-brute label all FRAMES and are scored on those ERR. The bench
# rewrites its report after every point, straight into $OUT/bench, so a timeout keeps what
# was measured.
#
# On the bare device machine (no network), from the repository root, wheels in .whl/:
#   OUT=/some/dir bash scripts/gpu_engine.sh
# CPU dry run with tiny sizes (the plumbing, a few minutes on a 2-core CPU):
#   DRY=1 OUT=/tmp/ge bash scripts/gpu_engine.sh
# Writes $OUT/env.txt (GPU, versions, the device line), $OUT/synth.log, $OUT/bench.log,
# $OUT/bench/{bench.json,table.txt,speed_vs_error.png} and $OUT/summary.txt.
set -uo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
OUT="${OUT:-$REPO/gpu_engine_out}"
WORK="${WORK:-/tmp/gpu_engine}"
DRY="${DRY:-0}"
# shellcheck disable=SC1091
. scripts/gpu_env.sh

if [ "$DRY" = 1 ]; then
  : "${FRAMES:=8}" "${ERR:=4}" "${BATCHES:=4 8}" "${SYNTH_SEQS:=2}" "${SYNTH_FRAMES:=6}"
  : "${HAND_VERTS:=778}" "${REPEATS:=1}" "${WORKERS:=1}"
fi
FRAMES="${FRAMES:-16384}"; ERR="${ERR:-128}"; BATCHES="${BATCHES:-4096 1024}"
SYNTH_SEQS="${SYNTH_SEQS:-4}"; SYNTH_FRAMES="${SYNTH_FRAMES:-64}"; HAND_VERTS="${HAND_VERTS:-778}"
REPEATS="${REPEATS:-2}"; WORKERS="${WORKERS:-$(nproc)}"
BACKENDS="${BACKENDS:-mjx-gpu cpu reference}"
T_SYNTH="${T_SYNTH:-75}"; T_BENCH="${T_BENCH:-390}"

SUMMARY="$OUT/summary.txt"
: >"$SUMMARY"
note() { echo "$*" | tee -a "$SUMMARY"; }

note "# gpu_engine.sh, $(date -u +%FT%TZ), host $(hostname), DRY=$DRY, commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
{
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  "$PY" - <<'EOF'
import importlib.metadata as md
import jax
from egophi.sim.core.devices import detect, device_lines
print("jax", jax.__version__, "devices", jax.devices())
print(*device_lines(detect(), True), sep="\n")
for p in ("jax", "jaxlib", "jax-cuda12-plugin", "mujoco", "mujoco-mjx", "numpy", "open3d", "open3d-cpu", "libigl"):
    try:
        print(" ", p, md.version(p))
    except md.PackageNotFoundError:
        pass
EOF
} 2>&1 | tee "$OUT/env.txt" | tee -a "$SUMMARY"

note ""
note "## synth: $SYNTH_SEQS x $SYNTH_FRAMES frames of box_lid (t = $(($(date +%s) - t_start)) s)"
SYNTH="$WORK/synth_${SYNTH_SEQS}x${SYNTH_FRAMES}"  # synth resumes: a second call reuses it
limited "$T_SYNTH" "$PY" -m egophi.sim.cli synth --object box_lid --sequences "$SYNTH_SEQS" \
  --frames "$SYNTH_FRAMES" --image-size 64 64 --label-backend cpu --workers "$WORKERS" \
  --no-progress --out "$SYNTH" 2>&1 | quiet | tee "$OUT/synth.log" | tail -n 3
FROM=()
if ls "$SYNTH"/sequences/*.npz >/dev/null 2>&1; then
  FROM=(--frames-from "$SYNTH")
else
  note "!!! no synth sequences: the bench runs without them"
fi

note ""
note "## bench: one process, bench frames + synth + ARCTIC fixture (t = $(($(date +%s) - t_start)) s)"
# shellcheck disable=SC2086
limited "$T_BENCH" "$PY" -m egophi.sim.cli bench --no-progress --objects box_lid "${FROM[@]}" \
  --arctic-fixture --frames "$FRAMES" --error-frames "$ERR" --hand-verts "$HAND_VERTS" \
  --batches $BATCHES --repeats "$REPEATS" --axes none --backends $BACKENDS --peers \
  --compile-cache "$WORK/jaxcache" --out "$OUT/bench" 2>&1 | quiet | tee "$OUT/bench.log" | tail -n 40
if [ -f "$OUT/bench/table.txt" ]; then
  note "### table"
  cat "$OUT/bench/table.txt" >>"$SUMMARY"
fi
note ""
note "done in $(($(date +%s) - t_start)) s"
