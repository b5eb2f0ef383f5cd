"""Arm motion planning behind one small adapter (mplib 0.1.1; a later mplib is a change to this file only).

``ArmPlanner.plan`` tries a screw motion (straight line in SE(3), deterministic, ~10 ms) and falls back to
RRTConnect (~50 ms). mplib's IK restarts and OMPL draw from process-global generators; both are re-seeded from
the caller's seed before every plan so that the same episode gives the same path.
"""

from __future__ import annotations

import ctypes
import glob
import os
from dataclasses import dataclass

import mplib
import numpy as np
import sapien

MOVE_GROUP = "panda_hand_tcp"
VELOCITY_SCALE = 0.9
"""Fraction of the Panda's joint velocity limits used by the time parameterisation."""
ACCELERATION_SCALE = 0.9
RRT_PLANNING_TIME = 1.0
"""Seconds OMPL may spend on one RRTConnect query."""


@dataclass(frozen=True)
class PlanResult:
    status: str
    """``screw`` or ``rrt`` on success, else the planners' failure messages."""
    positions: np.ndarray | None
    """(T, 7) arm joint positions, one per control step; None when planning failed."""

    @property
    def ok(self) -> bool:
        return self.positions is not None


def _seed_native_generators(seed: int) -> None:
    """Seed libc's rand (pinocchio's random IK restarts) and OMPL's seed generator."""
    seed = int(seed) % (2**31 - 1) + 1  # OMPL ignores 0
    ctypes.CDLL(None).srand(ctypes.c_uint(seed))
    ompl = _ompl_library()
    if ompl is not None:
        ompl._ZN4ompl3RNG7setSeedEm(ctypes.c_ulong(seed))


_OMPL: list = []


def _ompl_library():
    if not _OMPL:
        libs = glob.glob(os.path.join(os.path.dirname(mplib.__file__), os.pardir, "mplib.libs", "libompl*.so*"))
        lib = ctypes.CDLL(libs[0]) if libs else None
        if lib is not None:
            _quiet_console_bridge()
        _OMPL.append(lib)
    return _OMPL[0]


def _quiet_console_bridge() -> None:
    # OMPL logs "random number generation already started" on every re-seed; it is expected here
    libs = glob.glob(os.path.join(os.path.dirname(mplib.__file__), os.pardir, "mplib.libs", "libconsole_bridge*"))
    if libs:
        ctypes.CDLL(libs[0])._ZN14console_bridge11setLogLevelENS_8LogLevelE(ctypes.c_int(4))  # LOG_NONE


class ArmPlanner:
    """Plans Panda arm joint paths to tool-centre-point poses given in the world frame."""

    def __init__(self, urdf: str, link_names: list[str], joint_names: list[str], base_pose: sapien.Pose,
                 time_step: float) -> None:
        self.base_pose = base_pose
        self.time_step = time_step
        self._planner = mplib.Planner(
            urdf=urdf,
            srdf=urdf.replace(".urdf", ".srdf"),
            user_link_names=link_names,
            user_joint_names=joint_names,
            move_group=MOVE_GROUP,
        )
        self._planner.joint_vel_limits = np.asarray(self._planner.joint_vel_limits) * VELOCITY_SCALE
        self._planner.joint_acc_limits = np.asarray(self._planner.joint_acc_limits) * ACCELERATION_SCALE

    def plan(self, target: sapien.Pose, qpos: np.ndarray, seed: int) -> PlanResult:
        """Joint path from ``qpos`` (full robot qpos, 9) to the world-frame tool pose ``target``."""
        local = self.base_pose.inv() * target
        goal = np.concatenate([local.p, local.q])
        qpos = np.asarray(qpos, dtype=np.float64).copy()
        _seed_native_generators(seed)
        screw = self._planner.plan_screw(goal, qpos, time_step=self.time_step, wrt_world=False)
        if screw["status"] == "Success":
            return PlanResult("screw", np.asarray(screw["position"], dtype=np.float64))
        rrt = self._planner.plan_qpos_to_pose(goal, qpos, time_step=self.time_step, wrt_world=False,
                                              planning_time=RRT_PLANNING_TIME, planner_name="RRTConnect")
        if rrt["status"] == "Success":
            return PlanResult("rrt", np.asarray(rrt["position"], dtype=np.float64))
        return PlanResult(f"screw: {screw['status']}; rrt: {rrt['status']}", None)
