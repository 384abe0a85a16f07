#!/usr/bin/env bash
# System (Debian/Ubuntu) libraries that EgoPHI's headless rendering needs, and nothing else.
#
# Why: `egophi-sim synth` and the tests render images with MuJoCo's offscreen renderer, which
# needs OpenGL without a screen: EGL (libEGL + Mesa's EGL driver, software rendering on a CPU)
# and libGL. OSMesa is an optional fallback for machines where EGL does not start.
#
#   bash scripts/setup_system.sh             install what is missing (apt-get; sudo when not root)
#   bash scripts/setup_system.sh --check     only report; exit 1 and print the command if missing
#   bash scripts/setup_system.sh --osmesa    also install the OSMesa fallback (libosmesa6)
#
# Idempotent: it installs only packages whose library is missing, so a second run does nothing.
set -euo pipefail
check=0; osmesa=0
for arg in "$@"; do
  case "$arg" in
    --check) check=1 ;;
    --osmesa) osmesa=1 ;;
    -h|--help) sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "setup_system: unknown option $arg (see --help)" >&2; exit 2 ;;
  esac
done

# package  library it provides  why
wanted=(
  "libegl1 libEGL.so.1 EGL loader: MuJoCo's headless (MUJOCO_GL=egl) rendering"
  "libegl-mesa0 libEGL_mesa.so.0 Mesa's EGL driver: software (llvmpipe) rendering without a GPU"
  "libgl1 libGL.so.1 OpenGL library that MuJoCo's renderer links"
)
[ "$osmesa" = 1 ] && wanted+=("libosmesa6 libOSMesa.so OSMesa: fallback renderer (MUJOCO_GL=osmesa) where EGL fails")

have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
need=()
for entry in "${wanted[@]}"; do
  read -r pkg lib why <<<"$entry"
  if have_lib "$lib"; then
    echo "setup_system: ok       $pkg ($lib)"
  else
    echo "setup_system: missing  $pkg ($lib): $why"
    need+=("$pkg")
  fi
done
[ ${#need[@]} -eq 0 ] && { echo "setup_system: nothing to install"; exit 0; }

SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo "
install_cmd="${SUDO}apt-get update && ${SUDO}apt-get install -y ${need[*]}"
if [ "$check" = 1 ]; then
  again="bash scripts/setup_system.sh"; [ "$osmesa" = 1 ] && again+=" --osmesa"
  echo "setup_system: to install them, run: $again   (it runs: $install_cmd)"
  exit 1
fi
if ! command -v apt-get >/dev/null; then
  echo "setup_system: no apt-get here; install the libraries above with your package manager" >&2
  exit 1
fi
echo "setup_system: installing ${need[*]} ($install_cmd)"
${SUDO}apt-get update -qq
${SUDO}apt-get install -y -qq "${need[@]}"
echo "setup_system: done"
