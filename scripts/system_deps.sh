#!/usr/bin/env bash
# System packages the project needs beyond Python: Mesa's offscreen OpenGL (libosmesa6),
# for rendering without a GPU (MUJOCO_GL=osmesa), and Xvfb, a virtual display for the
# human-play window's headless test. Installs only what is missing.
set -euo pipefail
missing=()
ldconfig -p 2>/dev/null | grep -q 'libOSMesa\.so' || missing+=(libosmesa6)
command -v Xvfb >/dev/null || missing+=(xvfb)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
