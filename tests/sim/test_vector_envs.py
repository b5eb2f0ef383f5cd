"""Gymnasium's vector API: sync and async (default start method and spawn) run and give each env's own
instruction, after reset and after a step; forking a process that already runs a simulator is a clear error."""

import subprocess
import sys

import pytest

pytest.importorskip("sapien")

pytestmark = pytest.mark.sim

CHECK = """
import numpy as np, gymnasium, sugar_envs
def main():
    env = gymnasium.make_vec("SugarPickLift-v0", num_envs=2, vectorization_mode={mode!r}, vector_kwargs={kwargs!r},
                             variation=None)
    obs, info = env.reset(seed=[0, 3])
    assert tuple(obs["instruction"]) == tuple(info["instruction"]), (obs["instruction"], info["instruction"])
    assert obs["instruction"][0] != obs["instruction"][1] and obs["pointcloud"].shape == (2, 4096, 6)
    obs, _, _, _, info = env.step(np.tile(np.array([0, 0, 0.4, 0, 1, 0, 0, 1], np.float32), (2, 1)))
    assert tuple(obs["instruction"]) == tuple(info["instruction"])
    env.close()
    print("ok", obs["instruction"])
if __name__ == "__main__":
    main()
"""


def run(code: str) -> subprocess.CompletedProcess:
    # a fresh interpreter each: the default start method forks, and this test process already runs simulators
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize("mode, kwargs", [("sync", {}), ("async", {}), ("async", {"context": "spawn"})],
                         ids=["sync", "async-default", "async-spawn"])
def test_vector_envs_return_each_envs_instruction(mode, kwargs):
    out = run(CHECK.format(mode=mode, kwargs=kwargs))
    assert out.returncode == 0 and out.stdout.startswith("ok"), out.stderr[-3000:]


def test_a_fork_of_a_process_running_a_simulator_is_refused_with_the_way_out():
    code = ("import os, sugar_envs; from sugar_envs.options import EnvOptions\n"
            "env = EnvOptions().make('SugarReachTarget-v0'); env.reset(seed=0)\n"
            "pid = os.fork()\n"
            "if pid == 0:\n"
            "    try:\n"
            "        EnvOptions().make('SugarReachTarget-v0').reset(seed=0)\n"
            "    except RuntimeError as error:\n"
            "        print(error, flush=True); os._exit(3)\n"
            "    os._exit(0)\n"
            "print('child exit', os.waitpid(pid, 0)[1] >> 8)\n")
    out = run(code)
    assert "child exit 3" in out.stdout and "context': 'spawn'" in out.stdout, out.stdout + out.stderr[-2000:]
