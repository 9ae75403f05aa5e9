#!/usr/bin/env bash
# Print the path of a uv of the pinned version, installing it into build/tools (a tool venv beside
# the project's .venv, so the dev set-up stays exactly what constraints/dev.txt locks) when missing.
# Used by scripts/lock.sh (the locks) and scripts/robot_pc_check.sh (the lowest-versions install).
set -euo pipefail
cd "$(dirname "$0")/.."
UV_VERSION=0.13.15
TOOLS=build/tools
PY=${PYTHON:-python3}
if [[ ! -x $TOOLS/bin/uv ]] || [[ $("$TOOLS/bin/uv" --version 2>/dev/null | awk '{print $2}') != "$UV_VERSION" ]]; then
  [[ -x $TOOLS/bin/python ]] || "$PY" -m venv "$TOOLS" >&2
  "$TOOLS/bin/python" -m pip install -q "uv==$UV_VERSION" >&2
fi
echo "$PWD/$TOOLS/bin/uv"
