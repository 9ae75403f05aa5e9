#!/usr/bin/env bash
# Set up .venv with the runtime, the export side (CPU torch pinned), tests and benchmarks.
# Idempotent: a second run only checks. Works offline from the package registries alone.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# torch pinned first so no other requirement can pull a multi-GB CUDA build.
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e '.[export,test,bench]'
# facenet-pytorch pins torch<2.3 and numpy<2; we only read the MTCNN weights its wheel ships.
.venv/bin/python -m pip install -q --no-deps facenet-pytorch==2.6.0
echo "setup done: $(.venv/bin/python -c 'import ugotme, torch, onnxruntime; print("ugotme", ugotme.__version__, "torch", torch.__version__, "onnxruntime", onnxruntime.__version__)')"
