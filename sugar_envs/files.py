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


def save_figure_atomic(figure, path: Path, dpi: int) -> Path:
    """Save the matplotlib ``figure`` as ``path`` through a temporary file and a rename (a half-written PNG never
    replaces a good one), then close it."""
    import matplotlib.pyplot as plt

    tmp = path.with_name(f".{path.name}.tmp.png")
    try:
        figure.savefig(tmp, dpi=dpi)
        tmp.replace(path)
    finally:
        plt.close(figure)
        tmp.unlink(missing_ok=True)
    return path
