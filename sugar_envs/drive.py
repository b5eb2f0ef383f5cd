"""The Panda's joint drive targets written straight to SAPIEN's joints, as ManiSkill's ``pd_joint_pos`` sets them.

ManiSkill's controller turns every control step's action into torch tensors, splits, clips and broadcasts them,
and writes them joint by joint through its wrappers: about 0.45 ms a control step on these CPUs, more than the
physics of most tasks, and a keystep takes 20-60 control steps. ``DirectDrive`` writes the same float32 targets to
the same joints in the same order and runs the same simulation hooks, so episodes are bit-identical
(``tests/sim/test_direct_drive.py`` runs every task's expert both ways). CPU simulation only: on the GPU the
targets live in one device buffer and ManiSkill's path is the fast one.
"""

from __future__ import annotations

import numpy as np
import torch


class DirectDrive:
    """Drive targets of the arm's seven joints and the two fingers of one ManiSkill Panda (single CPU scene)."""

    def __init__(self, task) -> None:
        controllers = task.agent.controller.controllers
        arm, gripper = controllers["arm"], controllers["gripper"]
        for name, controller in (("arm", arm), ("gripper", gripper)):
            if controller.config.use_delta or controller.config.interpolate:
                raise ValueError(f"DirectDrive writes absolute targets once per control step; the {name} "
                                 f"controller uses deltas or interpolates")
        if arm.config.normalize_action:
            raise ValueError("DirectDrive passes arm joint positions through; the arm controller normalises them")
        self._task = task
        self._arm_joints = [joint._objs[0] for joint in arm.joints]
        self._finger_joints = [joint._objs[0] for joint in gripper.joints]
        self._gripper = gripper
        self._finger_targets: dict[float, np.ndarray] = {}

    def finger_targets(self, command: float) -> np.ndarray:
        """(2,) float32 finger targets for a gripper command, by the gripper controller's own arithmetic (clip,
        scale, mimic), computed once per command."""
        if command not in self._finger_targets:
            self._gripper.set_action(torch.tensor([[command]], dtype=torch.float32))
            self._finger_targets[command] = self._gripper._target_qpos[0].numpy().astype(np.float32).copy()
        return self._finger_targets[command]

    def step(self, arm_qpos: np.ndarray, gripper_command: float) -> None:
        """One control step: set the nine targets, then the simulation steps with ManiSkill's hooks around them."""
        arm_targets = np.asarray(arm_qpos[: len(self._arm_joints)]).astype(np.float32)
        for joint, target in zip(self._arm_joints, arm_targets, strict=True):
            joint.drive_target = np.array([target], np.float32)
        for joint, target in zip(self._finger_joints, self.finger_targets(gripper_command), strict=True):
            joint.drive_target = np.array([target], np.float32)
        task = self._task
        task._before_control_step()
        for _ in range(task._sim_steps_per_control):
            task._before_simulation_step()
            task.scene.step()
            task._after_simulation_step()
        task._after_control_step()
