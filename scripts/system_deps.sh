#!/usr/bin/env bash
# System packages the project needs beyond Python: Mesa's offscreen OpenGL (libosmesa6),
# for rendering without a GPU (MUJOCO_GL=osmesa), and Xvfb, a virtual display for the
# human-play window's headless test, and Debian's Chromium with its ChromeDriver
# (chromium, chromium-driver: /usr/bin/chromium, /usr/bin/chromedriver) for the study
# page's browser test (tests/study/test_study_browser.py, Selenium). Installs only what is missing.
set -euo pipefail
missing=()
ldconfig -p 2>/dev/null | grep -q 'libOSMesa\.so' || missing+=(libosmesa6)
command -v Xvfb >/dev/null || missing+=(xvfb)
command -v chromium >/dev/null || missing+=(chromium)
command -v chromedriver >/dev/null || missing+=(chromium-driver)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
