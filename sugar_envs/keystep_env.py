"""The Gymnasium keystep env: one action = the next gripper keystep, reached by a motion planner.

``step`` plans the arm to the commanded tool pose with the gripper state kept (screw motion, then RRTConnect),
executes the joint path through ManiSkill's joint-position controller without rendering, retries (like SUGAR's
evaluator: up to ``max_retries`` attempts until the tool is within ``retry_tolerance``), then opens or closes
the gripper if the openness changed, renders the three cameras once and checks success. The observation is
described in ``sugar_envs.observation``; docs/environment.md has the whole contract.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import gymnasium
import numpy as np
import sapien
import torch
from gymnasium import spaces

from sugar_envs.actions import parse_action
from sugar_envs.cameras import CAMERA_UIDS, read_pictures
from sugar_envs.drive import DirectDrive
from sugar_envs.fusion import FusedCloud, fuse_points
from sugar_envs.observation import MAX_KEYSTEPS, is_int, observation_space
from sugar_envs.options import EnvOptions
from sugar_envs.planning import ArmPlanner
from sugar_envs.registry import get_task
from sugar_envs.robot import GRIPPER_LINKS, ROBOT_UIDS
from sugar_envs.vulkan import has_nvidia_device

GRIPPER_OPEN_COMMAND, GRIPPER_CLOSED_COMMAND = 1.0, -1.0
GRIPPER_STEPS = 8
"""Control steps (20 Hz) given to the gripper to open or close."""
SETTLE_STEPS = 10
"""Extra control steps holding the last waypoint until the arm is still."""


class _SimulatorProcess:
    """Whether this process started a simulator, and whether it is a fork of one that had (SAPIEN's render device
    does not survive a fork: the child hangs on first use)."""

    def __init__(self):
        self.forked_after_start = False
        self._watching = False

    def started(self) -> None:
        if not self._watching:
            os.register_at_fork(after_in_child=self._mark_child)
            self._watching = True

    def _mark_child(self) -> None:
        self.forked_after_start = True


_process = _SimulatorProcess()


@dataclass
class StepTiming:
    """Wall-clock seconds of the last keystep, split as in the benchmark (not in ``info``: not deterministic)."""

    plan: float = 0.0
    execute: float = 0.0
    observe: float = 0.0


class KeystepEnv(gymnasium.Env):
    """Keystep env of one registered task; make it with ``gymnasium.make(task_id, **options)``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, task: str, options: EnvOptions | dict | None = None, render_mode: str | None = None,
                 **fields):
        """
        Args:
            task: registered task id.
            options: an ``EnvOptions`` (or a dict of its fields); without it, its fields may be given as keywords
                (``variation=3, observation=dict(num_points=2048)``). Unknown keywords are errors.
            render_mode: None or ``rgb_array`` (the three camera images side by side).
        """
        if options is not None and fields:
            raise ValueError(f"give either options= or its fields as keywords, not both (got {sorted(fields)})")
        options = EnvOptions.from_dict(options if options is not None else fields)
        self.spec_task = get_task(task)
        self.options = options
        self.config = options.observation
        if options.variation is not None:
            self._check_variation(options.variation)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.default_variation = options.variation
        self.max_retries = options.max_retries
        self.retry_tolerance = options.retry_tolerance
        self.render_mode = render_mode
        self.keep_table = self.spec_task.keep_table if self.config.keep_table is None else self.config.keep_table
        self._task = self._planner = None  # built on first use (see ``task``)
        self.observation_space = observation_space(self.config)
        self.action_space = spaces.Box(
            low=np.array([*self.config.workspace_low, -1, -1, -1, -1, 0], np.float32),
            high=np.array([*self.config.workspace_high, 1, 1, 1, 1, 1], np.float32),
            dtype=np.float32,
        )
        self.timing = StepTiming()
        self._episode_seed = 0
        self._keystep = 0
        self._gripper_open = True
        self._episode_over: str | None = "the env has not been reset"
        self._physics_stepped = False  # since the scene was built
        self._drive: DirectDrive | None = None
        self._images: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        variation = options.pop("variation", self.default_variation)
        if variation is None:
            variation = int(self.np_random.integers(self.spec_task.num_variations))
        self._check_variation(variation)
        if options:
            raise ValueError(f"unknown reset option(s) {sorted(options)}; known: ['variation']")
        self._episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        # PhysX keeps state that set_pose / set_velocity do not reset (an episode after another one drifts by
        # 1e-5-1e-4 m from the grasp on, with identical inputs): once the simulation has stepped, the episode
        # starts in a rebuilt scene (~25 ms more), so it depends only on its seed
        rebuild, self._physics_stepped = self._physics_stepped, False
        self.task.reset(seed=self._episode_seed, options={"variation": int(variation), "reconfigure": rebuild})
        self._drive = None if self.task.gpu_sim_enabled else DirectDrive(self.task)  # a rebuild makes new joints
        self._keystep = 0
        self._gripper_open = True
        self._episode_over = None
        start = time.perf_counter()
        obs = self._observe()
        self.timing = StepTiming(observe=time.perf_counter() - start)
        return obs, self._info(self._task_state()["success"])

    def step(self, action):
        if self._episode_over is not None:
            raise RuntimeError(f"{self.spec_task.id}: {self._episode_over}; call reset() before step()")
        space = self.action_space
        position, quat, want_open, clipped = parse_action(action, space.low[:3], space.high[:3])
        target = sapien.Pose(p=position, q=quat)
        timing = StepTiming()
        status, steps, attempts, error = "not planned", 0, 0, self._distance_to(position)
        for attempts in range(1, self.max_retries + 1):
            start = time.perf_counter()
            plan = self.planner.plan(target, self._qpos(), seed=self._episode_seed * 1000 + self._keystep * 16
                                     + attempts)
            timing.plan += time.perf_counter() - start
            status = plan.status
            start = time.perf_counter()
            if plan.ok:
                steps += self._follow(plan.positions)
            timing.execute += time.perf_counter() - start
            error = self._distance_to(position)
            if error <= self.retry_tolerance or not plan.retryable:
                break
        start = time.perf_counter()
        if want_open != self._gripper_open:
            steps += self._actuate_gripper(want_open)
        timing.execute += time.perf_counter() - start
        self._keystep += 1
        start = time.perf_counter()
        obs = self._observe()
        timing.observe = time.perf_counter() - start
        self.timing = timing
        state = self._task_state()
        success = state["success"]
        info = self._info(success)
        info.update(planner_status=status, position_error=float(error), attempts=attempts,
                    low_level_steps=steps, action_clipped=clipped, task_state=state)
        if success:  # truncation is Gymnasium's TimeLimit, which sugar_envs.wrappers.EpisodeGuard watches
            self._episode_over = f"the episode terminated (success) at keystep {self._keystep}"
        return obs, float(success), success, False, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return np.concatenate([self._images[uid] for uid in CAMERA_UIDS], axis=1)

    def close(self):
        if self._task is not None:
            self._task.close()
            self._task = self._planner = None

    def start_simulator(self) -> None:
        """Build the simulator now (otherwise the first reset does), e.g. to keep its cost out of a timing."""
        if self._task is None:
            self._build_simulation()

    @property
    def task(self):
        """The ManiSkill task env, built on first use: an env that is only made (for example the one Gymnasium's
        AsyncVectorEnv makes in the parent to read the spaces) starts no simulator, so the workers it forks can."""
        self.start_simulator()
        return self._task

    @property
    def planner(self) -> ArmPlanner:
        self.start_simulator()
        return self._planner

    def _build_simulation(self) -> None:
        if _process.forked_after_start:
            raise RuntimeError(
                "this process was forked from one that had already started a SAPIEN simulation, which hangs; make "
                "vector envs with gymnasium.make_vec(..., vector_kwargs={'context': 'spawn'}), or before any env of "
                "this process has been reset")
        _process.started()
        self._physics_stepped = False
        options, config = self.options, self.config
        self._task = self.spec_task.env_cls(
            obs_mode="none", reward_mode="none", control_mode="pd_joint_pos",
            robot_uids=ROBOT_UIDS[options.robot_mesh], image_size=config.image_size,
            shader_pack=config.shader_pack,
            lowest_observed_z=None if self.render_mode == "rgb_array" else float(config.workspace_low[2]),
            sensor_configs=dict(width=config.image_size, height=config.image_size, shader_pack=config.shader_pack),
            sim_backend=options.sim_backend,
            render_backend=options.render_backend or ("gpu" if has_nvidia_device() else "cpu"),
        )
        robot = self._task.agent.robot
        self._planner = ArmPlanner(
            urdf=self._task.agent.urdf_path,
            link_names=[link.get_name() for link in robot.get_links()],
            joint_names=[joint.get_name() for joint in robot.get_active_joints()],
            base_pose=robot.pose.sp,
            time_step=self._task.control_timestep,
        )

    # ------------------------------------------------------------------ helpers
    @property
    def segmentation_id_map(self) -> dict:
        """Segmentation id -> ManiSkill actor or link, to name ``instance_id`` values."""
        return self.task.segmentation_id_map

    def expert_keysteps(self) -> list[np.ndarray]:
        """The scripted expert's keystep actions for the current episode (call right after ``reset``)."""
        return self.spec_task.expert(self.task)

    def _check_variation(self, variation) -> None:
        if not (is_int(variation) and 0 <= variation < self.spec_task.num_variations):
            raise ValueError(f"{self.spec_task.id}: variation must be an int in "
                             f"[0, {self.spec_task.num_variations}), got {variation!r}")

    def _qpos(self) -> np.ndarray:
        return self.task.agent.robot.get_qpos()[0].cpu().numpy()

    def _distance_to(self, position: np.ndarray) -> float:
        return float(np.linalg.norm(self.task.tcp_position() - position))

    def _gripper_command(self) -> float:
        return GRIPPER_OPEN_COMMAND if self._gripper_open else GRIPPER_CLOSED_COMMAND

    def _control(self, arm_qpos: np.ndarray) -> None:
        self._physics_stepped = True
        if self._drive is not None:
            self._drive.step(arm_qpos, self._gripper_command())
            return
        action = np.concatenate([arm_qpos[:7], [self._gripper_command()]]).astype(np.float32)
        self.task._step_action(torch.from_numpy(action)[None])

    def _follow(self, path: np.ndarray) -> int:
        for qpos in path:
            self._control(qpos)
        for settle in range(SETTLE_STEPS):
            if self.task.agent.is_static(0.05)[0]:
                return len(path) + settle
            self._control(path[-1])
        return len(path) + SETTLE_STEPS

    def _actuate_gripper(self, want_open: bool) -> int:
        self._gripper_open = want_open
        hold = self._qpos()
        for _ in range(GRIPPER_STEPS):
            self._control(hold)
        return GRIPPER_STEPS

    def _task_state(self) -> dict[str, bool | float]:
        """The task's own evaluation now: ``success`` and the conditions it is made of (``grasped``, ``offset``, ...),
        as plain bools and floats."""
        return {name: (bool(value[0]) if value.dtype == torch.bool else float(value[0]))
                for name, value in self.task.evaluate().items()}

    def _info(self, success: bool) -> dict:
        instructions = self.task.instructions()
        return {"instruction": instructions[0], "instructions": tuple(instructions),
                "variation": self.task.variation, "success": success}

    def _observe(self) -> dict:
        cloud = self._capture_cloud()
        tcp = self.task.agent.tcp.pose
        return {
            "pointcloud": np.concatenate([cloud.xyz, cloud.rgb], axis=1),
            "instance_id": cloud.instance_id,
            "gripper_pose": np.concatenate([tcp.p[0].cpu().numpy(), tcp.q[0].cpu().numpy()]).astype(np.float32),
            "gripper_open": np.array([1.0 if self._gripper_open else 0.0], np.float32),
            "keystep": np.array([min(self._keystep, MAX_KEYSTEPS)], np.int32),
            "instruction": self.task.instructions()[0],
        }

    def camera_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render the three cameras and return their raw points, before fusion: world xyz (M, 3) float64, rgb
        (M, 3) uint8 and segmentation ids (M,) int32 (0 = no geometry)."""
        task = self.task
        task.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        xyz, rgb, seg = [], [], []
        sensors = task.scene.sensors
        for uid in CAMERA_UIDS:
            sensors[uid].capture()
        # every picture read before the first torch call (the camera poses): see read_pictures
        pictures = [read_pictures(sensors[uid], self.config.shader_pack) for uid in CAMERA_UIDS]
        for uid, (colour, position_mm, segmentation) in zip(CAMERA_UIDS, pictures, strict=True):
            cam2world = sensors[uid].get_params()["cam2world_gl"][0].cpu().numpy().astype(np.float64)
            points = position_mm.reshape(-1, 3).astype(np.float64) / 1000.0
            xyz.append(points @ cam2world[:3, :3].T + cam2world[:3, 3])
            rgb.append(colour.reshape(-1, 3))
            seg.append(segmentation.reshape(-1))
            if self.render_mode == "rgb_array":
                self._images[uid] = colour
        return np.concatenate(xyz), np.concatenate(rgb), np.concatenate(seg)

    def fuse(self, xyz: np.ndarray, rgb: np.ndarray, segmentation: np.ndarray, fusion=fuse_points) -> FusedCloud:
        """The observation cloud of raw camera points, with this env's options and the keystep's sampling seed
        (``fusion`` is ``fuse_points`` or a function of its signature: tests and the benchmark pass references)."""
        return fusion(
            xyz, rgb, segmentation,
            workspace_low=np.asarray(self.config.workspace_low), workspace_high=np.asarray(self.config.workspace_high),
            num_points=self.config.num_points, voxel_size=self.config.voxel_size, keep_table=self.keep_table,
            table_margin=self.config.table_margin, rng=np.random.default_rng([self._episode_seed, self._keystep]),
            drop_ids=self.dropped_robot_ids(),
        )

    def robot_link_ids(self) -> dict[int, str]:
        """Segmentation id -> name of each of the robot's links."""
        robot = self.task.agent.robot
        return {i: entity.name for i, entity in self.segmentation_id_map.items()
                if getattr(entity, "articulation", None) is robot}

    def dropped_robot_ids(self) -> list[int]:
        """Segmentation ids of the robot links that ``robot_points`` leaves out of the cloud."""
        if self.config.robot_points == "all":
            return []
        kept = GRIPPER_LINKS if self.config.robot_points == "gripper" else ()
        return sorted(i for i, name in self.robot_link_ids().items() if name not in kept)

    def _capture_cloud(self) -> FusedCloud:
        return self.fuse(*self.camera_points())
