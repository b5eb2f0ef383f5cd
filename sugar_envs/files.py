"""Writing result files so that a reader never sees a half-written one."""

from __future__ import annotations

import json
from pathlib import Path


def write_json_atomic(path: str | Path, payload) -> Path:
    """Write ``payload`` as indented JSON to ``path`` through a temporary file and a rename (parents created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp"
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)
    return path
