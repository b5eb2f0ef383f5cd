"""The safe and the bank notes shared by the put-money and take-money tasks.

Safe frame: origin at the middle of the front opening on the table, x axis the outward normal of the opening
(the safe's body lies at x < 0), z up. Its three shelves are the tops of a plinth and of two plates between the
side walls; the door is fixed wide open, folded back into the front plane beside the opening. The plinth lifts
the bottom shelf so that a horizontal gripper reaching into it keeps its hand clear of the table.
"""

from __future__ import annotations

import numpy as np
import torch

from sugar_envs.assets import add_box, grip_material, new_builder, yaw_pose
from sugar_envs.base_task import to_yaw_frame
from sugar_envs.geometry import rotate_z
from sugar_envs.registry import Variations

INNER_HALF_WIDTH = 0.11
"""Half the inner width (m) of the safe, across its opening."""
INNER_DEPTH = 0.2
"""Inner depth (m) of the safe, from the opening to the back wall."""
WALL = 0.015
SHELF_TOPS = (0.075, 0.21, 0.345)
"""Heights (m) of the bottom, middle and top shelf surfaces; 13.5 cm apart so that the front edge above a shelf
passes above the wrist camera of a gripper pointing down just in front of it."""
SHELF_THICKNESS = 0.015
ROOF_BOTTOM = 0.48
SHELF_NAMES = ("bottom", "middle", "top")
SHELF_ORDINALS = ("first", "second", "third")
SHELF_VARIATIONS = Variations("shelf", ("s", "o"), tuple(zip(SHELF_NAMES, SHELF_ORDINALS, strict=True)))
"""Variation = shelf (0 bottom, 1 middle, 2 top), filling ``{s}`` with its name and ``{o}`` with its ordinal."""

NOTE_HALF = (0.08, 0.03, 0.01)
"""Half sizes (m) of a stack of bank notes: 16 x 6 x 2 cm (length along its x, width along y)."""
NOTE_DENSITY = 400.0
"""kg/m^3: about 80 g a stack."""
ON_SHELF_TOLERANCE = 0.01
"""Largest distance (m) of a stack's centre height from resting flat on a shelf."""

STEEL = (0.22, 0.24, 0.27)
SHELF_GREY = (0.6, 0.62, 0.65)
NOTE_GREEN = (0.45, 0.62, 0.42)


def build_safe(scene):
    """The safe as one kinematic actor (its parts are convex boxes; the compartments are the space between)."""
    builder = new_builder(scene, (0.5, 0.5, 0))
    outer_half_width = INNER_HALF_WIDTH + WALL
    back = -INNER_DEPTH - WALL
    height = ROOF_BOTTOM + WALL
    centre_x = back / 2
    add_box(builder, (-back / 2, outer_half_width, SHELF_TOPS[0] / 2), (centre_x, 0, SHELF_TOPS[0] / 2), STEEL)
    for top in SHELF_TOPS[1:]:
        add_box(builder, (INNER_DEPTH / 2, INNER_HALF_WIDTH, SHELF_THICKNESS / 2),
                (-INNER_DEPTH / 2, 0, top - SHELF_THICKNESS / 2), SHELF_GREY)
    add_box(builder, (-back / 2, outer_half_width, WALL / 2), (centre_x, 0, ROOF_BOTTOM + WALL / 2), STEEL)
    for sign in (-1, 1):
        add_box(builder, (-back / 2, WALL / 2, height / 2), (centre_x, sign * (INNER_HALF_WIDTH + WALL / 2),
                                                             height / 2), STEEL)
    add_box(builder, (WALL / 2, INNER_HALF_WIDTH, height / 2), (back + WALL / 2, 0, height / 2), STEEL)
    # the door, swung open by half a turn about its hinge on the +y front edge: it lies in the front plane
    door_half = (WALL / 2, outer_half_width, height / 2)
    door_centre = (WALL / 2 + 0.002, 2 * outer_half_width, height / 2)
    add_box(builder, door_half, door_centre, STEEL)
    add_box(builder, (0.01, 0.012, 0.03), (WALL + 0.012, door_centre[1] + 0.06, height / 2), (0.75, 0.7, 0.4),
            collision=False)
    return builder.build_kinematic(name="safe")


def build_notes(scene, name: str):
    """A stack of bank notes: a thin box with a paper band round its middle (visual only)."""
    builder = new_builder(scene, (0.5, -0.5, NOTE_HALF[2]))
    add_box(builder, NOTE_HALF, (0, 0, 0), NOTE_GREEN, NOTE_DENSITY, material=grip_material())
    add_box(builder, (0.012, NOTE_HALF[1] + 0.001, NOTE_HALF[2] + 0.001), (0, 0, 0), (0.95, 0.93, 0.85),
            collision=False)
    return builder.build(name=name)


def safe_to_world(origin, yaw: float, local) -> np.ndarray:
    """A point given in the safe frame (``origin`` x y, ``yaw``) in world coordinates."""
    local = np.asarray(local, float)
    return np.array([*(np.asarray(origin, float)[:2] + rotate_z(local[:2], yaw)), local[2]])


def world_to_safe(safe, points: torch.Tensor) -> torch.Tensor:
    """(B, 3) world points in the frame of the ``safe`` actor (B, 3)."""
    w, _, _, z = safe.pose.q.unbind(1)
    return to_yaw_frame(points - safe.pose.p, 2 * torch.atan2(z, w))


def place_safe(safe, origin, yaw: float) -> None:
    safe.set_pose(yaw_pose([*origin[:2], 0.0], yaw))


def on_shelf(local: torch.Tensor, shelf: int) -> torch.Tensor:
    """Whether notes with centre ``local`` (B, 3, safe frame) lie on shelf ``shelf``, their centre inside the safe."""
    inside = (local[:, 0] < 0) & (local[:, 0] > -INNER_DEPTH) & (local[:, 1].abs() < INNER_HALF_WIDTH)
    height = (local[:, 2] - SHELF_TOPS[shelf] - NOTE_HALF[2]).abs() < ON_SHELF_TOLERANCE
    return inside & height
