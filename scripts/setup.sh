#!/usr/bin/env bash
# Idempotent set-up for drlab: libLLVM >= 17 (Mitsuba's CPU backend), Chromium (report tests),
# a .venv with torch installed first (CPU build when there is no NVIDIA GPU), then drlab[test]
# with the numeric libraries at the releases of scripts/constraints.txt.
# The second run is quick: every step checks before it acts, and pip is skipped while
# pyproject.toml and the constraints are unchanged since the last successful install (stamp
# file in .venv).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"

have_llvm() {  # any libLLVM with major version >= 17
  for f in /usr/lib/*/libLLVM*.so* /usr/lib/llvm-*/lib/libLLVM*.so* /usr/local/lib/libLLVM*.so*; do
    [ -e "$f" ] || continue
    v=$(basename "$f" | sed -nE 's/^libLLVM(-|\.so\.)([0-9]+).*/\2/p')
    [ -n "$v" ] && [ "$v" -ge 17 ] && return 0
  done
  return 1
}
apt_updated=0
apt_install() {
  command -v apt-get >/dev/null || { echo "setup: apt-get not found; install $* by hand" >&2; return 1; }
  [ $apt_updated -eq 1 ] || { $SUDO apt-get update -qq; apt_updated=1; }
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "$@" >/dev/null
}
if ! have_llvm; then echo "setup: installing libllvm19 (Mitsuba llvm_* variants need libLLVM >= 17)"; apt_install libllvm19; fi
if [ "${DRLAB_SKIP_CHROMIUM:-0}" != 1 ] && ! command -v chromium >/dev/null; then
  echo "setup: installing chromium (headless report tests)"; apt_install chromium || echo "setup: chromium not installed; report browser test will fail" >&2
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.drlab-installed
want=$(cat pyproject.toml scripts/setup.sh scripts/constraints.txt | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && .venv/bin/python -c "import drlab.framework, torch, mitsuba" 2>/dev/null; then
  echo "setup: up to date"; exit 0
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  if command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1; then
    .venv/bin/pip install -q "torch>=2.13,<2.15"
  else
    # the CPU build that lies on disk; a plain 'torch' would download a CUDA build of several GB
    .venv/bin/pip install -q torch==2.13.0
  fi
fi
# the numeric libraries at the releases the recorded numbers were measured with
.venv/bin/pip install -q -c scripts/constraints.txt -e ".[test]"
echo "$want" > "$stamp"
echo "setup: done"
