#!/usr/bin/env bash
# Create .venv and install kinova-bcil with its dev tools. torch==2.13.0 goes in first: that CPU build is on this
# machine's disk, while an unpinned torch would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  .venv/bin/python -m pip install -q "torch==2.13.0" || .venv/bin/python -m pip install -q "torch>=2.3"
fi
.venv/bin/python -m pip install -q -e ".[dev]"
# Videos (--video) need an offscreen OpenGL: say which system package is missing (nothing else depends on it).
if ! .venv/bin/python -c "from kinova_bcil.tasks.video import gl_available; raise SystemExit(gl_available() is None)" \
    >/dev/null 2>&1; then
  echo "setup: no offscreen OpenGL, so --video will refuse to run; install EGL (Debian: apt-get install libegl1" \
       "libegl-mesa0 libgl1-mesa-dri) or OSMesa (apt-get install libosmesa6)" >&2
fi
