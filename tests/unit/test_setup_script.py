"""scripts/setup.sh refuses a new install on a disk without room for it, before it creates anything."""

import os
import subprocess
import sys
from pathlib import Path

SETUP = Path(__file__).resolve().parents[2] / "scripts" / "setup.sh"


def run_setup(venv: Path, free_gb: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "SUGAR_VENV": str(venv), "SUGAR_SETUP_FREE_GB": str(free_gb), "PYTHON": sys.executable}
    return subprocess.run(["bash", str(SETUP)], env=env, capture_output=True, text=True, timeout=60)


def test_a_new_install_without_room_stops_before_making_the_venv(tmp_path):
    venv = tmp_path / "missing" / "venv"
    result = run_setup(venv, free_gb=10**9)  # more than any disk holds
    assert result.returncode == 1
    assert "MB free on" in result.stderr and f"{10**9} GB" in result.stderr
    assert str(tmp_path) in result.stderr  # names the nearest existing folder of the venv's path
    assert not venv.parent.exists()
