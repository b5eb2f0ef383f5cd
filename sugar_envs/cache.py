"""Where generated files live (the low-poly Panda, procedural meshes, collected demos): one place for both sides."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """``$SUGAR_CACHE`` or ``~/.cache/sugar_envs``."""
    return Path(os.environ.get("SUGAR_CACHE", Path.home() / ".cache" / "sugar_envs"))
