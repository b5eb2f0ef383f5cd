"""Take money out of safe.

**Task description:** an open safe (door fixed open) holds a stack of bank notes on each of its three shelves,
each sticking out of the opening by ``PROTRUSION``; take the stack from the named shelf and put it on the table
in front of the safe.

**Instructions:** "take the money out of the {s} shelf and place it on the table" / "take the stack of money out
of the {s} shelf and place it on the table" / "get the money from the {s} shelf", each with {s} = bottom, middle,
top and again with {s} = first, second, third.

**Randomisations:** the task z-rotation is uniform in +-pi/2 (0: the opening faces the robot); the front of the
safe stands ``STANDOFF`` from ``TASK_CENTRE`` towards the robot's side of the opening, jittered by up to
``TASK_JITTER`` per axis (so the safe never overlaps the arm's rest pose); each stack is shifted sideways by up
to ``NOTE_LATERAL``; variation = shelf (0 bottom, 1 middle, 2 top).

**Success conditions:** the chosen stack lies flat on the table (centre below ``ON_TABLE_HEIGHT``) inside the
area in front of the safe (``FRONT_AREA_X`` from the opening, within ``FRONT_AREA_HALF_WIDTH`` of its axis),
AND it is not grasped.

**Keysteps (expert):** 1. in front of the stack's protruding end, gripper horizontal pointing into the safe,
open; 2. slide the fingers round the end, close; 3. pull the stack straight out; 4. lower it over the table in
front of the safe, release.
"""

from __future__ import annotations

import numpy as np

from sugar_envs.actions import keystep
from sugar_envs.assets import yaw_pose
from sugar_envs.base_task import SugarTaskEnv
from sugar_envs.geometry import horizontal_quat, reachable_approach, rotate_z
from sugar_envs.registry import register_task
from sugar_envs.tasks._safe import (
    NOTE_HALF,
    SHELF_NAMES,
    SHELF_TOPS,
    SHELF_VARIATIONS,
    build_notes,
    build_safe,
    place_safe,
    safe_to_world,
    world_to_safe,
)

TASK_CENTRE = np.array([0.03, 0.0])
STANDOFF = 0.15
"""Distance (m) from ``TASK_CENTRE`` to the front of the safe, along the opening's normal."""
TASK_JITTER = 0.03
PROTRUSION = 0.03
"""How far (m) each stack sticks out of the opening: the fingers close on it without touching the shelf."""
NOTE_LATERAL = 0.03

FRONT_AREA_X = (0.05, 0.45)
"""Range (m) of distances in front of the opening where a stack counts as taken out."""
FRONT_AREA_HALF_WIDTH = 0.25
ON_TABLE_HEIGHT = NOTE_HALF[2] + 0.01
"""Largest centre height (m) of a stack lying on the table."""

GRASP_DEPTH = 0.008
"""Distance (m) of the tool behind the stack's outer end: the fingertips reach 1.8 cm over the stack, enough
to hold it and short enough to pass its sides on an approach turned by ``MIN_APPROACH_OFFSET``."""
PRE_GRASP_DISTANCE = 0.08
PULL_OUT = 0.22
"""Tool distance (m) in front of the opening once the stack is pulled out."""
PULL_RISE = 0.01
"""Height (m) the stack is lifted while pulled out, so it does not drag on the shelf."""
PLACE_DISTANCE = 0.24
PLACE_HEIGHT = 0.07
"""Tool height (m) at release: a horizontal hand (its camera down 5.8 cm) stays clear of the table."""


def _instructions() -> tuple[str, ...]:
    templates = ("take the money out of the {s} shelf and place it on the table",
                 "take the stack of money out of the {s} shelf and place it on the table",
                 "get the money from the {s} shelf")
    # the {o} forms name the shelf by its ordinal (first, second, third)
    return templates + tuple(t.replace("{s}", "{o}") for t in templates)


@register_task("SugarTakeMoney-v0", keystep_limit=4, variations=SHELF_VARIATIONS, instructions=_instructions())
class TakeMoney(SugarTaskEnv):
    def build_objects(self) -> None:
        self.safe = build_safe(self.scene)
        self.notes = [build_notes(self.scene, f"bank_notes_{name}") for name in SHELF_NAMES]

    def place_objects(self) -> None:
        # safe frame x = the opening's outward normal, facing the robot (-x) at rotation 0
        self.safe_yaw = np.pi + self.rng.uniform(-np.pi / 2, np.pi / 2)
        normal = rotate_z([1.0, 0.0], self.safe_yaw)
        self.origin = TASK_CENTRE - STANDOFF * normal + self.rng.uniform(-TASK_JITTER, TASK_JITTER, size=2)
        place_safe(self.safe, self.origin, self.safe_yaw)
        self.note_lateral = self.rng.uniform(-NOTE_LATERAL, NOTE_LATERAL, size=len(self.notes))
        for notes, top, lateral in zip(self.notes, SHELF_TOPS, self.note_lateral, strict=True):
            local = [PROTRUSION - NOTE_HALF[0], lateral, top + NOTE_HALF[2]]
            notes.set_pose(yaw_pose(safe_to_world(self.origin, self.safe_yaw, local), self.safe_yaw))

    @property
    def target(self):
        return self.notes[self.variation]

    def evaluate(self) -> dict:
        local = world_to_safe(self.safe, self.target.pose.p)
        in_front = ((local[:, 0] > FRONT_AREA_X[0]) & (local[:, 0] < FRONT_AREA_X[1])
                    & (local[:, 1].abs() < FRONT_AREA_HALF_WIDTH))
        on_table = local[:, 2] < ON_TABLE_HEIGHT
        released = ~self.agent.is_grasping(self.target)
        return {"success": in_front & on_table & released, "in_front": in_front, "on_table": on_table,
                "released": released}

    def expert_keysteps(self) -> list[np.ndarray]:
        lateral = self.note_lateral[self.variation]
        height = SHELF_TOPS[self.variation] + NOTE_HALF[2]
        grasp = safe_to_world(self.origin, self.safe_yaw, [PROTRUSION - GRASP_DEPTH, lateral, height])
        # into the safe, turned a little where needed for the arm to reach it (the closing fingers then turn
        # the stack in line with them); pulled back out along the same line
        approach = reachable_approach(-rotate_z([1.0, 0.0, 0.0], self.safe_yaw), grasp)
        quat = horizontal_quat(approach, grasp)
        front = PROTRUSION - GRASP_DEPTH
        pulled = grasp - (PULL_OUT - front) * approach + [0, 0, PULL_RISE]
        placed = grasp - (PLACE_DISTANCE - front) * approach
        return [
            keystep(grasp - PRE_GRASP_DISTANCE * approach, quat, gripper_open=True),
            keystep(grasp, quat, gripper_open=False),
            keystep(pulled, quat, gripper_open=False),
            keystep([placed[0], placed[1], PLACE_HEIGHT], quat, gripper_open=True),
        ]
