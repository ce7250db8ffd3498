#!/usr/bin/env bash
# Quickstart 1: set up .venv if needed, then run a 30-step closed-loop demo over real Zenoh.
set -euo pipefail
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
exec magician demo "$@"
