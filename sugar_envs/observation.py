"""The observation contract of every Sugar keystep env (one place; tests check it).

``obs`` is a dict:

=================  ===============  =========  ===============================================================
key                shape            dtype      meaning
=================  ===============  =========  ===============================================================
``pointcloud``     (N, 6)           float32    fused cloud of the three cameras: xyz (world frame, metres) then
                                               rgb in [0, 1]; N = ``num_points`` (default 4096), cropped to the
                                               workspace box, table removed unless kept, robot links
                                               kept as ``robot_points`` says, 5 mm voxels
``instance_id``    (N,)             int32      per-point entity id (ManiSkill segmentation id; the env's
                                               ``segmentation_id_map`` names it)
``gripper_pose``   (7,)             float32    tool-centre-point pose: position (world, m), quaternion w x y z
``gripper_open``   (1,)             float32    commanded gripper state: 1 open, 0 closed
``keystep``        (1,)             int32      keysteps taken in this episode (0 after reset)
``instruction``    text                        the task's first paraphrase for this variation
=================  ===============  =========  ===============================================================

``info`` always carries ``instruction``, ``instructions`` (every paraphrase), ``variation`` and ``success``;
after a step also ``planner_status``, ``position_error`` (m), ``attempts`` and ``low_level_steps``.
The network's normalisation ((xyz - c) / r, rgb * 2 - 1) belongs to the policy, not the env.
"""

from __future__ import annotations

import string
from dataclasses import asdict, dataclass, field, fields

import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import read_from_shared_memory

MAX_KEYSTEPS = 1000
"""Upper bound of the ``keystep`` entry (the episode limit itself comes from the Gymnasium registration)."""
MAX_INSTRUCTION_LENGTH = 256
INSTRUCTION_CHARSET = string.ascii_letters + string.digits + " ,.'-"


ROBOT_POINTS = ("all", "gripper", "none")
"""Choices of ``ObservationConfig.robot_points``."""


def is_int(value) -> bool:
    """An int that is not a bool (``True`` is an int to Python, never a count here)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def is_number(value) -> bool:
    """An int or float that is not a bool."""
    return is_int(value) or isinstance(value, (float, np.floating))


@dataclass(frozen=True)
class ObservationConfig:
    """How the keystep observation is rendered and fused."""

    image_size: int = 128
    """Width and height (pixels) of each of the three cameras."""
    num_points: int = 4096
    """Fixed number N of points in the fused cloud."""
    voxel_size: float = 0.005
    """Voxel edge (m) of the down-sampling; 0 disables it."""
    keep_table: bool | None = None
    """Keep table points; None = the task's default (only slide-block keeps them)."""
    table_margin: float = 0.005
    """Points at or below table top + margin (m) are the table."""
    robot_points: str = "all"
    """Robot points in the cloud: ``all`` its links, only the ``gripper`` (hand and fingers), or ``none``."""
    workspace_low: tuple[float, float, float] = (-0.55, -0.6, -0.01)
    """Lower corner (m, world) of the crop box."""
    workspace_high: tuple[float, float, float] = (0.55, 0.6, 0.9)
    """Upper corner (m, world) of the crop box."""
    shader_pack: str = field(default="minimal")
    """SAPIEN shader pack of the cameras (``minimal`` is fastest; ``default`` for nicer pictures)."""

    def __post_init__(self) -> None:
        if not (is_int(self.image_size) and 16 <= self.image_size <= 2048):
            raise ValueError(f"image_size must be an int in [16, 2048], got {self.image_size!r}")
        if not (is_int(self.num_points) and self.num_points > 0):
            raise ValueError(f"num_points must be a positive int, got {self.num_points!r}")
        if not (is_number(self.voxel_size) and self.voxel_size >= 0 and np.isfinite(self.voxel_size)):
            raise ValueError(f"voxel_size must be a number >= 0 (m), got {self.voxel_size!r}")
        if not (is_number(self.table_margin) and self.table_margin >= 0):
            raise ValueError(f"table_margin must be a number >= 0 (m), got {self.table_margin!r}")
        if self.keep_table not in (None, True, False):
            raise ValueError(f"keep_table must be None, True or False, got {self.keep_table!r}")
        if self.robot_points not in ROBOT_POINTS:
            raise ValueError(f"robot_points must be one of {list(ROBOT_POINTS)}, got {self.robot_points!r}")
        corners = (self.workspace_low, self.workspace_high)
        if not all(isinstance(c, (tuple, list)) and len(c) == 3 and all(map(is_number, c)) for c in corners):
            raise ValueError(f"workspace_low and workspace_high must be three numbers each (m), got "
                             f"{self.workspace_low!r}, {self.workspace_high!r}")
        low, high = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
        if not np.all(low < high):
            raise ValueError(f"workspace_low {self.workspace_low} must be below workspace_high {self.workspace_high}")
        if self.shader_pack not in ("minimal", "default"):
            raise ValueError(f"shader_pack must be 'minimal' or 'default', got {self.shader_pack!r}")

    def to_dict(self) -> dict:
        """Plain JSON types (lists for the workspace corners)."""
        values = asdict(self)
        values["workspace_low"], values["workspace_high"] = list(self.workspace_low), list(self.workspace_high)
        return values

    @classmethod
    def from_dict(cls, values: dict) -> ObservationConfig:
        """Build from a plain dict; unknown keys are errors."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown observation option(s) {unknown}; known: {sorted(known)}")
        values = dict(values)
        for corner in ("workspace_low", "workspace_high"):
            if isinstance(values.get(corner), list):
                values[corner] = tuple(values[corner])
        return cls(**values)


def observation_space(config: ObservationConfig) -> spaces.Dict:
    """The Gymnasium space of the observation dict described in this module's docstring."""
    low = np.concatenate([np.asarray(config.workspace_low, np.float32), np.zeros(3, np.float32)])
    high = np.concatenate([np.asarray(config.workspace_high, np.float32), np.ones(3, np.float32)])
    n = config.num_points
    return spaces.Dict(
        {
            "pointcloud": spaces.Box(np.tile(low, (n, 1)), np.tile(high, (n, 1)), dtype=np.float32),
            "instance_id": spaces.Box(0, np.iinfo(np.int32).max, shape=(n,), dtype=np.int32),
            "gripper_pose": spaces.Box(
                np.array([-2, -2, -2, -1, -1, -1, -1], np.float32),
                np.array([2, 2, 2, 1, 1, 1, 1], np.float32),
                dtype=np.float32,
            ),
            "gripper_open": spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32),
            "keystep": spaces.Box(0, MAX_KEYSTEPS, shape=(1,), dtype=np.int32),
            "instruction": InstructionText(
                max_length=MAX_INSTRUCTION_LENGTH, min_length=1, charset=INSTRUCTION_CHARSET
            ),
        }
    )


class InstructionText(spaces.Text):
    """Gymnasium's Text space for the instruction, whose shared memory Gymnasium's AsyncVectorEnv reads live.

    AsyncVectorEnv decodes its observation buffers once, when it is made; for array spaces that gives views that
    follow the workers' writes, for a Text space a fixed tuple of strings (all 'a': the empty buffer). Registering
    a reader for this space (Gymnasium's extension point for spaces) makes it decode on every access instead."""


class LiveInstructions(tuple):
    """The instructions in an AsyncVectorEnv's shared memory, decoded whenever they are read."""

    def __new__(cls, space: InstructionText, memory, n: int):
        live = super().__new__(cls)
        live._space, live._memory, live._n = space, memory, n
        return live

    def decoded(self) -> tuple[str, ...]:
        rows = np.frombuffer(self._memory.get_obj(), dtype=np.int32).reshape(self._n, self._space.max_length)
        characters, count = self._space.character_list, len(self._space.character_set)
        return tuple("".join(characters[i] for i in row if i < count) for row in rows)

    def __getitem__(self, index):
        return self.decoded()[index]

    def __iter__(self):
        return iter(self.decoded())

    def __len__(self) -> int:
        return self._n

    def __eq__(self, other) -> bool:
        return self.decoded() == tuple(other)

    __hash__ = None

    def __repr__(self) -> str:
        return repr(self.decoded())

    def __deepcopy__(self, memo) -> tuple[str, ...]:
        return self.decoded()


@read_from_shared_memory.register(InstructionText)
def _read_live_instructions(space: InstructionText, shared_memory, n: int = 1) -> LiveInstructions:
    return LiveInstructions(space, shared_memory, n)

