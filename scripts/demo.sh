#!/usr/bin/env bash
# The main job on a small default: set up what is missing, then run every task's scripted expert,
# print success and timing, and write outputs/demo/tasks_overview.png. Extra arguments go to the demo.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
"${SUGAR_VENV:-$root/.venv}/bin/python" -m sugar_envs doctor --repeats 5
"${SUGAR_VENV:-$root/.venv}/bin/python" -m sugar_envs demo "$@"
