#!/usr/bin/env bash
# The test suite: set up what is missing, then pytest (default: everything but `slow`; pass -m slow for those).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
exec "${SUGAR_VENV:-$root/.venv}/bin/python" -m pytest "$@"
