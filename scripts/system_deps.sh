#!/usr/bin/env bash
# System packages the project needs beyond Python: Mesa's offscreen OpenGL (libosmesa6),
# for rendering without a GPU (MUJOCO_GL=osmesa). Installs only what is missing.
set -euo pipefail
if ! ldconfig -p 2>/dev/null | grep -q 'libOSMesa\.so'; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libosmesa6 >/dev/null
fi
