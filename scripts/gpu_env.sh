# Sourced by the GPU scripts (gpu_all.sh, gpu_engine.sh) after they set REPO, OUT, WORK and DRY:
# makes the output folders, installs the carried wheels on the bare device machine (not in a
# DRY run on the dev box), sets the quiet JAX/XLA environment and PY (the Python to run), and
# defines `limited SECONDS CMD...` (a timeout noted with the script's own `note`) and `quiet`.
mkdir -p "$OUT" "$WORK"
t_start=$(date +%s)
if [ "$DRY" != 1 ] && [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
  # shellcheck disable=SC1091
  . scripts/device_setup.sh || exit 1
fi
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false TF_CPP_MIN_LOG_LEVEL=2
PY="${PYTHON:-python3}"
limited() {  # $1 = seconds, rest = command; notes a timeout or failure instead of stopping
  local s="$1"; shift
  timeout --kill-after=10 "$s" "$@"; local rc=$?
  [ "$rc" -eq 0 ] || note "!!! exit $rc (124 = timeout after ${s}s): $*"
  return 0
}
quiet() { grep -v -e "import warp" -e "import mujoco_warp" -e "Using JAX default device" -e libtpu; }
