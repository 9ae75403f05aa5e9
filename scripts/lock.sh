#!/usr/bin/env bash
# Refresh the locks (README, "Deploy on the robot PC"): `bash scripts/lock.sh`, then run CI.
#   constraints/robot.txt  the runtime alone (`pip install ugotme`): a robot PC's tested install
#   constraints/dev.txt    the full set-up (export, test, bench, cluster extras) that scripts/setup.sh installs,
#                          without torch: setup.sh installs CPU torch 2.13.0 itself, first, and
#                          locking it would pull PyPI's CUDA build and its nvidia-* packages
# Both are resolved by uv (pinned in scripts/uv.sh) for CPython 3.11 on x86_64 Linux, the newest
# versions the ranges in pyproject.toml allow today. They are pip constraints files (-c).
set -euo pipefail
cd "$(dirname "$0")/.."
UV=$(bash scripts/uv.sh)
excludes=$(mktemp)
trap 'rm -f "$excludes"' EXIT
echo torch > "$excludes"
common=(--python-version 3.11 --python-platform x86_64-unknown-linux-gnu --quiet
        --custom-compile-command "bash scripts/lock.sh")
"$UV" pip compile pyproject.toml "${common[@]}" -o constraints/robot.txt
"$UV" pip compile pyproject.toml --extra export --extra test --extra bench --extra cluster --excludes "$excludes" \
  "${common[@]}" -o constraints/dev.txt
if grep -qiE '^(torch|nvidia-|triton)' constraints/dev.txt; then
  echo "constraints/dev.txt pins torch or CUDA packages: refusing it" >&2
  exit 1
fi
echo "wrote constraints/robot.txt ($(grep -c '==' constraints/robot.txt) pins) and constraints/dev.txt ($(grep -c '==' constraints/dev.txt) pins) with $("$UV" --version)"
