"""Pre-trained checkpoints shipped inside the package, loadable by name (``--init sugar-cpu``).

Each is a folder under ``sugar_policy/weights/`` with ``model.safetensors`` (fp16 but the modules its provenance's
``float32`` lists), ``pretrained.json`` (the configs) and ``provenance.json`` (the commands, corpus, steps, commit,
the weights' SHA-256 and the evaluation numbers); ``tests/unit/test_shipped_weights.py`` checks the hash and that the
weights load into the policy.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

WEIGHTS_ROOT = Path(__file__).resolve().parent.parent / "weights"
SHIPPED = {name: name for name in ("sugar-cpu", "sugar-cpu-places", "sugar-cpu-choice", "sugar-cpu-grasp",
                                   "sugar-cpu-grasp-12k")}
"""Name -> folder under ``sugar_policy/weights``."""
PROVENANCE_FILE = "provenance.json"


def shipped_dir(name: str) -> Path:
    if name not in SHIPPED:
        raise KeyError(f"no shipped checkpoint {name!r}; shipped: {sorted(SHIPPED)}")
    path = WEIGHTS_ROOT / SHIPPED[name]
    if not (path / "model.safetensors").exists():
        raise FileNotFoundError(f"the shipped checkpoint {name} is missing from this installation ({path})")
    return path


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def provenance(name: str) -> dict:
    return json.loads((shipped_dir(name) / PROVENANCE_FILE).read_text())
