#!/usr/bin/env bash
# Quickstart 2: set up .venv if needed, then run the test suite (extra arguments go to pytest).
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$root"
exec python -m pytest "$@"
