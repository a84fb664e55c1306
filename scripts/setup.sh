#!/usr/bin/env bash
# Create .venv and install kinova-bcil with its dev tools. torch==2.13.0 goes in first: that CPU build is on this
# machine's disk, while an unpinned torch would pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
# The tests build the fake Kinova SDK (a small C library) with the machine's C compiler: install one only if missing.
if ! command -v cc >/dev/null 2>&1 && ! command -v gcc >/dev/null 2>&1 && ! command -v clang >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    apt-get install -y -q gcc libc6-dev >/dev/null || { apt-get update -q >/dev/null && apt-get install -y -q gcc libc6-dev >/dev/null; }
  else
    echo "setup.sh: no C compiler; the fake-SDK tests will be skipped (install gcc to run them)" >&2
  fi
fi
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
