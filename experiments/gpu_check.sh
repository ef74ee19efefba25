#!/usr/bin/env bash
# One prepared GPU check for a machine with a CUDA GPU (about 5 minutes on one H100; see experiments/gpu_check.py).
#   bash experiments/gpu_check.sh [out=DIR] [steps=6] [frames=50]
#   bash experiments/gpu_check.sh dry_run=true      # tiny sizes on the CPU: checks the script end to end
# Python: $PYTHON, else .venv/bin/python, else python3 (it needs a CUDA build of torch for the real check).
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ] && .venv/bin/python -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
    PY=.venv/bin/python
  elif command -v python3 >/dev/null && python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
    PY=python3
  else
    PY=$([ -x .venv/bin/python ] && echo .venv/bin/python || echo python3)
  fi
fi
exec timeout 480 "$PY" experiments/gpu_check.py "$@"
