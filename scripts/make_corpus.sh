#!/usr/bin/env bash
# The default pre-training corpus, resumable: run it again after an interruption and it makes what is missing.
#   CORPUS_DIR (default outputs/corpus), WORKERS (default 2).
# 1. every catalogue object's grasp library, with a lift-tested sample (report in the grasp cache);
# 2. 20k multi-object scenes and 10k single objects from the training split;
# 3. held-out corpora (objects never drawn for training) and a validation corpus (training objects, other seeds).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
bc="$root/.venv/bin/sugar-bc"
out="${CORPUS_DIR:-$root/outputs/corpus}"
workers="${WORKERS:-2}"
"$bc" grasps --catalogue default --workers "$workers"
"$bc" scenes --kind multi --count 20000 --seed 0 --out "$out/multi" --workers "$workers"
"$bc" scenes --kind single --count 10000 --seed 1 --out "$out/single" --workers "$workers"
"$bc" scenes --kind multi --count 500 --seed 2 --out "$out/val-multi" --workers "$workers"
"$bc" scenes --kind single --count 500 --seed 3 --out "$out/val-single" --workers "$workers"
"$bc" scenes --kind multi --split heldout --count 1000 --seed 4 --out "$out/heldout-multi" --workers "$workers"
"$bc" scenes --kind single --split heldout --count 500 --seed 5 --out "$out/heldout-single" --workers "$workers"
for corpus in multi single heldout-multi; do "$bc" scenes-inspect "$out/$corpus"; done
