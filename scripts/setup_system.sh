#!/usr/bin/env bash
# Debian packages for headless rendering (MuJoCo's renderer via EGL, OSMesa as fallback).
# Installs only what is missing; a no-op on machines that already have them.
set -euo pipefail
need=()
ldconfig -p | grep -q 'libEGL.so.1' || need+=(libegl1)
ldconfig -p | grep -q 'libEGL_mesa.so.0' || need+=(libegl-mesa0)
ldconfig -p | grep -q 'libGL.so.1' || need+=(libgl1)
ldconfig -p | grep -q 'libOSMesa.so' || need+=(libosmesa6)
if [ ${#need[@]} -gt 0 ]; then
  echo "setup_system: installing ${need[*]}"
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
