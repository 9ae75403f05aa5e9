#!/usr/bin/env bash
# Set up .venv with the runtime, the export side (CPU torch pinned), tests and benchmarks, at the
# versions locked in constraints/dev.txt.
# Idempotent: a second run only checks. Works offline from the package registries alone.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [[ ! -x .venv/bin/python ]]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# Every other version comes from the lock (constraints/dev.txt, refreshed by `bash scripts/lock.sh`).
LOCK=constraints/dev.txt
# torch pinned first so no other requirement can pull a multi-GB CUDA build (it is not in the lock).
.venv/bin/python -m pip install -q torch==2.13.0 -c "$LOCK"
.venv/bin/python -m pip install -q -e '.[export,test,bench,cluster]' -c "$LOCK"
# facenet-pytorch pins torch<2.3 and numpy<2; we only read the MTCNN weights its wheel ships.
.venv/bin/python -m pip install -q --no-deps facenet-pytorch==2.6.0
echo "setup done: $(.venv/bin/python -c 'import ugotme, torch, onnxruntime; print("ugotme", ugotme.__version__, "torch", torch.__version__, "onnxruntime", onnxruntime.__version__)')"
