#!/usr/bin/env bash
# The main job on a small default: set up what is missing; check the renderer; run every task's scripted expert
# and draw its observations (outputs/demo/tasks_overview.png); collect 10 demos of one task, train the cpu
# preset of the SUGAR policy for a short budget, evaluate it on 25 new scenes and print the table.
# Environment: DEMO_TASK (default SugarReachTarget-v0), DEMO_DEMOS (10), DEMO_MINUTES (training budget, 10),
# DEMO_STEPS (1500), DEMO_EPISODES (25).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
py="${SUGAR_VENV:-$root/.venv}/bin/python"
task="${DEMO_TASK:-SugarReachTarget-v0}"
demos="${DEMO_DEMOS:-10}"
out=outputs/demo
run="$out/run-$(date +%Y%m%d-%H%M%S)"

"$py" -m sugar_envs doctor --repeats 5
"$py" -m sugar_envs demo --episodes 3 --out "$out"
"$py" -m sugar_policy.cli collect --tasks "$task" --demos "$demos" --out "$out/demos"
"$py" -m sugar_policy.cli train --tasks "$task" --demos "$demos" --data "$out/demos" --preset cpu \
    --steps "${DEMO_STEPS:-1500}" --minutes "${DEMO_MINUTES:-10}" --out "$run"
"$py" -m sugar_policy.cli eval --checkpoint "$run" --episodes "${DEMO_EPISODES:-25}" --seed 200 --record 2
