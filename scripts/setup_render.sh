#!/usr/bin/env bash
# Debian packages for `jaxseq render`: MuJoCo's headless OpenGL through EGL (Mesa's
# software/llvmpipe driver works without a GPU), and OSMesa as the fallback backend
# (select it with MUJOCO_GL=osmesa).  Run as root (or with sudo) once per machine.
set -euo pipefail
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6
echo "render backends installed: use MUJOCO_GL=egl (default of the jaxseq command) or MUJOCO_GL=osmesa"
