#!/usr/bin/env bash
# Install like a robot PC and run it end to end (README, "Deploy on the robot PC"). .ci/run runs it
# after the test suite; run it alone with `bash scripts/robot_pc_check.sh` (needs .venv from
# scripts/setup.sh: it builds the wheel and exports the default bundle with the full set-up).
#
# For each install: a fresh venv, `pip install` of the wheel alone (no extras), `pip check`, torch
# (and onnx, transformers) absent, `ugotme --version`, `ugotme check BUNDLE`, then `ugotme keys`,
# `ugotme serve` with CURVE keys on free loopback ports and `ugotme robot` (the composed scene, a
# short scripted dialogue) against it: every turn answered; the server stopped by SIGTERM; and the
# torch-free text tests (tests/test_text.py: token ids on real MELD prompts) on that install's
# tokenizers. The installs:
#   latest  what a fresh `pip install ugotme` resolves today (no constraints)
#   locked  with constraints/robot.txt (the tested lock; it must pin everything installed)
#   lowest  the lowest versions the ranges in pyproject.toml allow (uv --resolution lowest-direct),
#           each of which must be its declared lower bound
# Settings: UGOTME_ROBOT_PC_VARIANTS (default "latest locked lowest"), UGOTME_ROBOT_PC_BUNDLE (a
# default bundle already exported: skips the export), UGOTME_ROBOT_PC_DIR (work folder, default
# ${TMPDIR:-/tmp}/ugotme-robot-pc). Exit 0 only when every check of every install held.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
PY=${PYTHON:-python3}
WORK=${UGOTME_ROBOT_PC_DIR:-${TMPDIR:-/tmp}/ugotme-robot-pc}
VARIANTS=${UGOTME_ROBOT_PC_VARIANTS:-latest locked lowest}
HELPER=$ROOT/scripts/robot_pc_assert.py
MELD_DEV=$ROOT/../shared/data/meld/dev_sent_emo.csv
SERVER_PID=""
T0=$SECONDS

say() { echo "robot-pc [$((SECONDS - T0)) s]: $*"; }
fail() { echo "robot-pc: FAILED: $*" >&2; exit 1; }
show() { echo "--- $1 (last lines)" >&2; tail -n "${2:-30}" "$1" >&2 || true; }

stop_server() {  # SIGTERM, then up to 30 s for a clean stop; sets SERVER_RC
  SERVER_RC=0
  [[ -n $SERVER_PID ]] || return 0
  kill -TERM "$SERVER_PID" 2>/dev/null || true
  local waited=0
  while kill -0 "$SERVER_PID" 2>/dev/null && ((waited < 30)); do sleep 1; waited=$((waited + 1)); done
  if kill -0 "$SERVER_PID" 2>/dev/null; then kill -KILL "$SERVER_PID" 2>/dev/null || true; fi
  wait "$SERVER_PID" 2>/dev/null || SERVER_RC=$?
  ((waited < 30)) || SERVER_RC=137
  SERVER_PID=""
}
trap 'stop_server' EXIT
trap 'exit 143' TERM INT

[[ -x .venv/bin/ugotme ]] || fail ".venv is missing: run bash scripts/setup.sh first"
for dir in dist logs lowest venv-latest venv-locked venv-lowest; do rm -rf "${WORK:?}/$dir"; done
mkdir -p "$WORK/logs"
LOGS=$WORK/logs
VERSION=$(.venv/bin/python -c 'import tomllib; print(tomllib.load(open("pyproject.toml", "rb"))["project"]["version"])')

# The wheel, as a release would build it (an isolated build from the registries).
timeout 600 .venv/bin/python -m pip wheel -q --no-deps . -w "$WORK/dist" > "$LOGS/wheel.log" 2>&1 \
  || { show "$LOGS/wheel.log"; fail "building the wheel"; }
WHEEL=$(ls "$WORK"/dist/ugotme-*.whl)
msg=$(.venv/bin/python "$HELPER" wheel "$WHEEL") || fail "wheel contents"
say "$msg"

# A default bundle exported by the full set-up.
BUNDLE=${UGOTME_ROBOT_PC_BUNDLE:-}
if [[ -z $BUNDLE ]]; then
  BUNDLE=$WORK/bundle
  t=$SECONDS
  timeout 1200 .venv/bin/ugotme --log-level WARNING export --default --int8 --out "$BUNDLE" --overwrite \
    > "$LOGS/export.log" 2>&1 || { show "$LOGS/export.log"; fail "exporting the default bundle"; }
  say "exported the default bundle (--int8) in $((SECONDS - t)) s: $BUNDLE"
fi
[[ -f $BUNDLE/manifest.json ]] || fail "$BUNDLE is not a bundle"

TURNS=$WORK/turns.jsonl
cat > "$TURNS" <<'EOF'
{"text": "I got the job!", "end": 1.0, "duration": 0.8, "speaker": "Ann"}
{"text": "Congratulations!", "end": 1.5, "from_robot": true}
{"text": "But I have to move away, and I will miss all of you.", "end": 2.3, "duration": 0.7, "speaker": "Ann"}
{"end": 2.8, "reset": true}
{"text": "Why did nobody tell me?", "end": 3.6, "duration": 0.7}
EOF
HUMAN_TURNS=3

install() {  # install VARIANT VENV: the wheel alone, as that variant resolves it
  local variant=$1 venv=$2
  case $variant in
    latest) timeout 900 "$venv/bin/python" -m pip install -q "$WHEEL" ;;
    locked) timeout 900 "$venv/bin/python" -m pip install -q "$WHEEL" -c "$ROOT/constraints/robot.txt" ;;
    lowest)
      local uv
      uv=$(bash scripts/uv.sh) || return 1
      mkdir -p "$WORK/lowest"
      timeout 300 "$uv" pip compile pyproject.toml --resolution lowest-direct --python "$venv/bin/python" --quiet \
        --no-header -o "$WORK/lowest/constraints.txt" || return 1
      timeout 900 "$venv/bin/python" -m pip install -q "$WHEEL" -c "$WORK/lowest/constraints.txt" ;;
    *) echo "unknown variant $variant" >&2; return 1 ;;
  esac
}

serve_and_talk() {  # serve_and_talk VARIANT VENV: keys, serve with CURVE, robot, stop
  local variant=$1 venv=$2 keys=$WORK/venv-$1/keys log=$LOGS/$1-serve.log out=$LOGS/$1-robot.jsonl
  timeout 60 "$venv/bin/ugotme" keys --out "$keys" > "$LOGS/$variant-keys.log" 2>&1 || { show "$LOGS/$variant-keys.log"; return 1; }
  # Not under `timeout`: it would signal its whole process group, the server twice. Bounded by the
  # start-up wait below, the robot's timeout and stop_server (TERM, 30 s, KILL), also on exit.
  "$venv/bin/ugotme" serve --bundle "$BUNDLE" --host 127.0.0.1 --frame-port 0 --turn-port 0 \
    --curve-dir "$keys" > "$LOGS/$variant-serve.out" 2> "$log" &
  SERVER_PID=$!
  local waited=0
  until grep -qs "serving bundle" "$log"; do
    kill -0 "$SERVER_PID" 2>/dev/null || { show "$log"; echo "the server exited at start-up" >&2; return 1; }
    ((waited < 240)) || { show "$log"; echo "the server did not start within 120 s" >&2; return 1; }
    sleep 0.5; waited=$((waited + 1))
  done
  grep -q "serving bundle.*; CURVE)" "$log" || { show "$log"; echo "the server is not using CURVE" >&2; return 1; }
  local fp tp
  fp=$(grep -o 'frames tcp://127.0.0.1:[0-9]*' "$log" | head -1 | grep -o '[0-9]*$')
  tp=$(grep -o 'turns tcp://127.0.0.1:[0-9]*' "$log" | head -1 | grep -o '[0-9]*$')
  timeout 120 "$venv/bin/ugotme" robot --server 127.0.0.1 --frame-port "$fp" --turn-port "$tp" \
    --curve-dir "$keys" --source scene --fps 15 --turns "$TURNS" --timeout 20 > "$out" 2> "$LOGS/$variant-robot.log" \
    || { show "$LOGS/$variant-robot.log"; show "$log"; echo "ugotme robot failed" >&2; return 1; }
  local msg
  msg=$("$venv/bin/python" "$HELPER" turns "$out" --human "$HUMAN_TURNS") || { show "$out"; return 1; }
  say "$variant: $msg"
  stop_server
  ((SERVER_RC == 0)) && grep -q "server stopped" "$log" \
    || { show "$log"; echo "the server did not stop cleanly (rc $SERVER_RC)" >&2; return 1; }
}

text_tests() {  # text_tests VARIANT VENV: tests/test_text.py on this install's tokenizers
  local variant=$1 venv=$2 log=$LOGS/$1-pytest.log
  timeout 600 "$venv/bin/python" -m pip install -q pytest pytest-timeout -c "$ROOT/constraints/dev.txt" \
    > "$LOGS/$variant-pytest-install.log" 2>&1 || { show "$LOGS/$variant-pytest-install.log"; return 1; }
  # From the work folder, so `ugotme` is the installed wheel, never the checkout.
  (cd "$WORK" && UGOTME_TEST_TOKENIZER="$BUNDLE/tokenizer.json" timeout 600 "$venv/bin/python" -m pytest -q \
    -p no:cacheprovider "$ROOT/tests/test_text.py") > "$log" 2>&1 || { show "$log"; return 1; }
  if [[ -f $MELD_DEV ]] && grep -q "skipped" "$log"; then
    show "$log"; echo "text tests skipped with MELD present" >&2; return 1
  fi
  local n tk
  n=$(grep -o '^[0-9]* passed' "$log" | tail -1 | cut -d' ' -f1)
  tk=$("$venv/bin/python" -c 'import tokenizers; print(tokenizers.__version__)')
  say "$variant: tests/test_text.py on tokenizers $tk: ok (${n:-?} tests)"
}

check_variant() {  # check_variant VARIANT
  local variant=$1 venv=$WORK/venv-$1 t=$SECONDS
  timeout 300 "$PY" -m venv "$venv" || return 1
  install "$variant" "$venv" > "$LOGS/$variant-install.log" 2>&1 || { show "$LOGS/$variant-install.log"; return 1; }
  say "$variant: installed in $((SECONDS - t)) s, $(du -sm "$venv" | cut -f1) MB venv; $("$venv/bin/python" "$HELPER" versions)"
  timeout 120 "$venv/bin/python" -m pip check || return 1
  local mod
  for mod in torch onnx transformers; do
    if "$venv/bin/python" -c "import $mod" 2>/dev/null; then echo "$mod is installed" >&2; return 1; fi
  done
  (cd "$WORK" && "$venv/bin/python" -c 'import sys, ugotme.runtime.text.prompt as t; sys.exit(not t.__file__.startswith(sys.prefix))') \
    || { echo "ugotme is not imported from the venv" >&2; return 1; }
  local msg
  case $variant in
    locked) msg=$("$venv/bin/python" "$HELPER" locked "$ROOT/constraints/robot.txt") || return 1; say "$variant: $msg" ;;
    lowest) msg=$(.venv/bin/python "$HELPER" bounds pyproject.toml "$WORK/lowest/constraints.txt") || return 1
            say "$variant: $msg" ;;
  esac
  local got
  got=$("$venv/bin/ugotme" --version) || return 1
  [[ $got == "ugotme $VERSION" ]] || { echo "ugotme --version says '$got', expected 'ugotme $VERSION'" >&2; return 1; }
  timeout 300 "$venv/bin/ugotme" check "$BUNDLE" > "$LOGS/$variant-check.log" 2>&1 \
    || { show "$LOGS/$variant-check.log"; echo "ugotme check failed" >&2; return 1; }
  say "$variant: $got; ugotme check passed"
  serve_and_talk "$variant" "$venv" || return 1
  text_tests "$variant" "$venv" || return 1
  say "$variant: passed in $((SECONDS - t)) s"
}

for variant in $VARIANTS; do
  check_variant "$variant" || fail "the $variant install (logs in $LOGS)"
done
say "all robot-PC installs passed ($VARIANTS)"
