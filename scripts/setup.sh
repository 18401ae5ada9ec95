#!/usr/bin/env bash
# Set up mjca on a fresh machine: the system library Open3D needs, a virtual environment in
# .venv, and mjca installed into it (editable, with the test tools). Safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

# Open3D loads libusb-1.0 at import time (Debian: libusb-1.0-0). ldconfig lives in sbin.
export PATH="$PATH:/usr/sbin:/sbin"
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "mjca setup: installing libusb-1.0-0 (needed by Open3D) with apt-get" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q libusb-1.0-0 >/dev/null 2>&1 || { apt-get update -q >/dev/null && apt-get install -y -q libusb-1.0-0 >/dev/null; }
  else
    echo "mjca setup: Open3D needs the system library libusb-1.0; install it first:" >&2
    echo "    sudo apt-get install libusb-1.0-0" >&2
    exit 1
  fi
fi

"$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || {
  echo "mjca setup: Python >= 3.10 is needed, $("$PYTHON" --version 2>&1) found" >&2; exit 1; }

if [ ! -x "$VENV/bin/python" ]; then
  "$PYTHON" -m venv "$VENV"
fi
stamp="$VENV/.mjca-installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet -e ".[test]"
  touch "$stamp"
fi
