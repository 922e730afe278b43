#!/usr/bin/env bash
# The test command: sets up the machine if needed, then runs pytest (fast tests by default;
# pass --runslow for the slow ones too, and any other pytest arguments) on every core:
# pytest-xdist workers, one test file per worker at a time (a file's module fixtures compile
# once), in conftest.py's order (the longest files first). TEST_WORKERS=N sets the count
# (0: no workers, one process).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$root/.ci/setup.sh"
cd "$root"
export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-$root/.jax_cache}"
workers="${TEST_WORKERS:-auto}"
if [ "$workers" = "0" ]; then
  exec .venv/bin/python -m pytest "$@"
fi
exec .venv/bin/python -m pytest -n "$workers" --dist loadfile --no-loadscope-reorder "$@"
