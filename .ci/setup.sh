#!/usr/bin/env bash
# Set up a fresh machine: system libraries, a virtual environment, the package with its test
# extras. Idempotent: each step is skipped when already done. Sourced by the README commands
# (experiments/reproduce.sh, tests/run.sh) and by .ci/run.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

# libusb-1.0-0: open3d's wheel links it (import fails without it).
# libosmesa6: MuJoCo's offscreen renderer without a GPU (the experiment's video).
need=()
for pkg in libusb-1.0-0 libosmesa6; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  sudo_cmd=""
  [ "$(id -u)" -ne 0 ] && sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "${need[@]}"
fi

py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
    found="not found"
    command -v "$py" >/dev/null 2>&1 && found="$("$py" --version 2>&1)"
    echo "vaufic_jax needs Python >= 3.11; '$py' is $found." >&2
    echo "Set PYTHON=/path/to/python3.11 (or newer) and run the command again." >&2
    exit 1
  fi
  "$py" -m venv .venv
fi
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [ ! -f "$stamp" ]; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[dev]"
  touch "$stamp"
fi
