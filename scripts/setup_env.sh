#!/usr/bin/env bash
# Creates or reuses the virtualenv at .venv/ in the repository root and installs the project into
# it, building the native ops against the TensorFlow that runs them (no build isolation).
# Idempotent: when nothing changed since the last install it returns in about a second.
# Source it (scripts/test.sh and scripts/demo.sh do); afterwards $PY is the venv's python.
#   VID2DEPTH_GPU=1   install the CUDA build of TensorFlow instead of tensorflow-cpu.
#   VID2DEPTH_PYTHON  the interpreter that creates the venv (default: python3).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="$VENV/bin/python"
TF_REQ='tensorflow-cpu>=2.16'
[ "${VID2DEPTH_GPU:-0}" = "1" ] && TF_REQ='tensorflow[and-cuda]>=2.16'

if [ ! -x "$PY" ]; then
  echo "[setup] creating $VENV"
  "${VID2DEPTH_PYTHON:-python3}" -m venv "$VENV"
fi

# Everything that decides what gets installed or built; a change to any of it reinstalls.
stamp_inputs() {
  cat "$ROOT/setup.py"
  echo "$TF_REQ"
  ls -l --time-style=+%s "$ROOT"/vid2depth_indoor/ops/*.cc "$ROOT"/vid2depth_indoor/ops/*.h 2>/dev/null || true
  "$PY" -c 'import sys; print(sys.version)'
}
STAMP="$VENV/.vid2depth_installed"
WANT="$(stamp_inputs | sha256sum | cut -d' ' -f1)"
HAVE="$(cat "$STAMP" 2>/dev/null || true)"
# Every op library is there and suits this CPU (one built on another machine with -march=native
# may use instructions this one lacks: it is rebuilt, not loaded).
ops_present() {
  "$PY" - "$ROOT" <<'PYEOF'
import glob, os, sys
root = sys.argv[1]
sys.path.insert(0, root)
from vid2depth_indoor.ops import _loader
ops = os.path.join(root, 'vid2depth_indoor', 'ops')
families = sorted({os.path.basename(p).split('_')[0] for p in glob.glob(os.path.join(ops, '*_*.cc'))})
paths = [os.path.join(ops, f'_{f}_ops.so') for f in families]
if not all(os.path.exists(p) for p in paths):
  sys.exit(1)
for p in paths:
  missing = _loader.missing_instructions(p)
  if missing:
    print(f'[setup] {os.path.basename(p)} was built for instructions this CPU lacks '
          f'({" ".join(missing)}): rebuilding it here')
    sys.exit(1)
PYEOF
}
if [ "$WANT" != "$HAVE" ] || ! ops_present; then
  echo "[setup] installing dependencies and building the native ops (first run: a few minutes)"
  export PIP_DISABLE_PIP_VERSION_CHECK=1
  "$PY" -m pip install -q --upgrade pip 'setuptools>=68' wheel
  "$PY" -m pip install -q "$TF_REQ"
  "$PY" -m pip install -q --no-build-isolation -e "$ROOT[test,charts]" >"$VENV/pip_install.log" 2>&1 ||
    { cat "$VENV/pip_install.log" >&2; echo "[setup] pip install failed (log above)" >&2; exit 1; }
  # pip's editable install builds the ops and copies them in place, but not always after a
  # source changed: build them in place again (--force: whatever is in build/ may be from
  # another CPU) only where a library is missing, older than a source or built for another CPU
  # (a fresh install skips this second build of about a minute).
  if ! ops_present || [ -n "$(find "$ROOT/vid2depth_indoor/ops" -maxdepth 1 \( -name '*.cc' -o \
      -name '*.h' \) -newer "$(ls -t "$ROOT"/vid2depth_indoor/ops/_*_ops.so | tail -n 1)")" ]; then
    (cd "$ROOT" && "$PY" setup.py -q build_ext --inplace --force >"$VENV/ops_build.log" 2>&1) ||
      { echo "[setup] building the ops failed; see $VENV/ops_build.log" >&2; exit 1; }
  fi
  "$PY" - "$ROOT" <<'PYEOF'
import json, os, sys
path = os.path.join(sys.argv[1], 'vid2depth_indoor', 'ops', '_build_status.json')
status = json.load(open(path)) if os.path.exists(path) else {}
for family, entry in sorted(status.items()):
  print(f"[setup] op library {family}: " + ('built' if entry.get('ok') else 'NOT built: ' + entry.get('error', '?')))
PYEOF
  echo "$WANT" > "$STAMP"
fi
export PY ROOT
