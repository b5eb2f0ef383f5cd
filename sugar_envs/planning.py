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
MAX_PATH_STEPS = 400
"""Longest accepted path (control steps, 20 s at 20 Hz); mplib's screw planner can return huge bogus paths."""
PANDA_SHOULDER = np.array([0.0, 0.0, 0.333])
"""Joint 2 (the shoulder) in the base frame."""
PANDA_REACH = 0.855 + 0.11 + 0.03
"""Shoulder-to-tool reach (m): the Panda's 855 mm plus hand and fingers, plus slack; beyond it no plan exists."""
GOAL_TOLERANCE = 0.01
"""A path counts only if its last configuration puts the tool within this distance (m) of the goal."""


@dataclass(frozen=True)
class PlanResult:
    """The outcome of one planning request."""

    status: str
    """``screw`` or ``rrt`` on success, else the planners' failure messages."""
    positions: np.ndarray | None
    """(T, 7) arm joint positions, one per control step; None when planning failed."""
    retryable: bool = True
    """False when trying again cannot help (the goal is out of the arm's reach)."""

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


TABLE_OBSTACLE_Z = -0.01
"""Height (m, world) of the plane of points standing for the table top in collision checks."""
TABLE_OBSTACLE_SPACING = 0.02


def table_obstacle_points(base_pose: sapien.Pose, half_extent: float = 1.0, clearance: float = 0.2) -> np.ndarray:
    """(M, 3) grid on the table plane around the base (world frame), minus a disc under the robot base."""
    axis = np.arange(-half_extent, half_extent + 1e-9, TABLE_OBSTACLE_SPACING)
    xx, yy = np.meshgrid(axis + base_pose.p[0], axis + base_pose.p[1])
    points = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, TABLE_OBSTACLE_Z)], axis=1)
    return points[np.linalg.norm(points[:, :2] - base_pose.p[:2], axis=1) > clearance]


class ArmPlanner:
    """Plans collision-free (robot and table) Panda arm paths to tool poses given in the world frame."""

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
        # mplib's planning world is the robot base frame: p_base = R^T (p_world - t)
        rotation = base_pose.to_transformation_matrix()[:3, :3]
        table_in_base = (table_obstacle_points(base_pose) - base_pose.p) @ rotation
        self._planner.update_point_cloud(table_in_base, radius=TABLE_OBSTACLE_SPACING / 2)

    def plan(self, target: sapien.Pose, qpos: np.ndarray, seed: int) -> PlanResult:
        """Joint path from ``qpos`` (full robot qpos, 9) to the world-frame tool pose ``target``."""
        local = self.base_pose.inv() * target
        goal = np.concatenate([local.p, local.q])
        distance = float(np.linalg.norm(goal[:3] - PANDA_SHOULDER))
        if distance > PANDA_REACH:
            return PlanResult(f"out of reach: {distance:.2f} m from the shoulder (reach {PANDA_REACH:.2f} m)",
                              None, retryable=False)
        qpos = np.asarray(qpos, dtype=np.float64).copy()
        _seed_native_generators(seed)
        screw = self._checked(self._planner.plan_screw(goal, qpos, time_step=self.time_step, wrt_world=False,
                                                       use_point_cloud=True), goal, qpos)
        if screw["status"] == "Success":
            return PlanResult("screw", screw["position"])
        rrt = self._checked(self._planner.plan_qpos_to_pose(goal, qpos, time_step=self.time_step, wrt_world=False,
                                                            planning_time=RRT_PLANNING_TIME,
                                                            planner_name="RRTConnect", use_point_cloud=True),
                              goal, qpos)
        if rrt["status"] == "Success":
            return PlanResult("rrt", rrt["position"])
        return PlanResult(f"screw: {screw['status']}; rrt: {rrt['status']}", None)

    def _checked(self, result: dict, goal: np.ndarray, qpos: np.ndarray) -> dict:
        """Reject 'successful' paths that are absurdly long or do not end at the goal."""
        if result["status"] != "Success":
            return result
        path = np.asarray(result["position"], dtype=np.float64)
        if len(path) > MAX_PATH_STEPS:
            return {"status": f"path of {len(path)} steps exceeds {MAX_PATH_STEPS}"}
        error = np.linalg.norm(self._tool_position(path[-1], qpos) - goal[:3])
        if error > GOAL_TOLERANCE:
            return {"status": f"path ends {error:.3f} m from the goal"}
        return {"status": "Success", "position": path}

    def _tool_position(self, arm_qpos: np.ndarray, full_qpos: np.ndarray) -> np.ndarray:
        """Tool position (base frame) at ``arm_qpos`` with the other joints as in ``full_qpos``."""
        qpos = full_qpos.copy()
        qpos[: len(arm_qpos)] = arm_qpos
        model = self._planner.pinocchio_model
        model.compute_forward_kinematics(qpos)
        return np.asarray(model.get_link_pose(self._planner.link_name_2_idx[MOVE_GROUP]))[:3]
