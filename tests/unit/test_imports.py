"""The pure modules load no simulator: the check runs in a fresh interpreter, whose sys.modules is its own."""

import subprocess
import sys

SIMULATOR_PACKAGES = ("sapien", "mani_skill", "mplib")


def test_pure_modules_the_task_list_and_the_policy_side_load_no_simulator():
    code = (
        "import sys\n"
        "import gymnasium\n"
        "import sugar_envs, sugar_envs.actions, sugar_envs.cache, sugar_envs.catalog, sugar_envs.fusion\n"
        "import sugar_envs.geometry, sugar_envs.observation, sugar_envs.options, sugar_envs.registry\n"
        "import sugar_envs.rollout, sugar_envs.sampling, sugar_envs.collection\n"
        "import sugar_policy.model, sugar_policy.trainer, sugar_policy.bc.dataset, sugar_policy.bc.train\n"
        "import sugar_policy.bc.heldout, sugar_policy.cli, sugar_policy.pretrain, sugar_policy.pretrain.batch\n"
        "import sugar_policy.pretrain.losses, sugar_policy.pretrain.model\n"
        "import sugar_envs.scenes.catalogue, sugar_envs.scenes.expressions, sugar_envs.scenes.shards\n"
        "import sugar_envs.scenes.generate, sugar_envs.scenes.corpus, sugar_envs.scenes.grasps\n"
        "import sugar_envs.scenes.grasp_report, sugar_envs.scenes.inspect_corpus\n"
        "ids = sugar_envs.task_ids()\n"
        "assert ids and all(gymnasium.spec(i).max_episode_steps >= 1 for i in ids)\n"
        f"print(sorted(m for m in sys.modules if m.split('.')[0] in {SIMULATOR_PACKAGES!r}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"simulator modules were imported: {out.stdout}"
