#!/usr/bin/env bash
# Before a first install: the virtual environment takes about 7 GB (torch's x86_64 wheel alone brings
# 5.5 GB of CUDA libraries). Stop with a clear message when the disk cannot hold it, instead of failing
# half-way through pip with "No space left on device".
# Leaner installs do not import here: torch 2.14.1 without its CUDA packages fails on libcudnn.so.9, and the
# CPU build of torch 2.13.0 with PyPI's torchvision 0.28.0 fails ("operator torchvision::nms does not exist").
set -euo pipefail
VENV="${1:-.venv}"
NEED_MB="${ATLAS_SETUP_NEED_MB:-7800}"
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import torch, torchvision" >/dev/null 2>&1; then
  exit 0  # torch is in place; what is left to install is small
fi
DIR="$(dirname "$VENV")"
while [ ! -d "$DIR" ]; do DIR="$(dirname "$DIR")"; done
FREE_MB=$(df -Pm "$DIR" | awk 'NR == 2 {print $4}')
if [ -n "$FREE_MB" ] && [ "$FREE_MB" -lt "$NEED_MB" ]; then
  echo "atlas setup: $VENV needs about $NEED_MB MB on the disk of $(cd "$DIR" && pwd), which has $FREE_MB MB free; free some space and run it again (ATLAS_SETUP_NEED_MB overrides the check)" >&2
  exit 1
fi
