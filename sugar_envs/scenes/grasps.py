"""Antipodal grasps for the Franka Panda hand: sampled once per object, reused in every scene it appears in.

An object's **grasp library** is sampled on its collision mesh in its own frame (``sample_antipodal_grasps``) and
cached on disk (``grasp_library``); a scene transforms it to the world (``GraspSet.transformed``), drops the grasps
whose hand would hit another object or the table (``collision_free_in_scene``) and gives every point of the scene's
point cloud the nearest surviving grasp of its own object (``label_points``).

Conventions. A grasp pose is the 4x4 pose of the tool centre point (TCP, midway between the fingertip pads) in
the object frame (library) or the world frame (scene): its z axis is the approach direction (from the palm toward
and through the object), its y axis the closing axis (the fingers move along +-y), x = y x z. ``contacts[:, 0]``
is the contact on the -y finger, ``contacts[:, 1]`` the one on the +y finger, and the width is their distance.
The TCP sits ``depth`` (one of ``GraspSamplerConfig.depths``) along +z beyond the contacts' midpoint: positive
depths put the object deeper between the fingers (the contacts at z = -depth in the TCP frame). Units: metres.

Libraries: ``trimesh.collision.CollisionManager`` (python-fcl) for the exact hand-box/mesh collision tests and
trimesh's ray casting (fast with embreex) for the opposite contacts. Pure numpy/trimesh: no simulator import.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import tempfile
import warnings
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import fcl
import numpy as np
import trimesh
from scipy.spatial import cKDTree
from trimesh.collision import CollisionManager

# --- the Panda hand as three boxes in the TCP frame ----------------------------------------------------------------
# From mani_skill/assets/robots/panda/panda_v2_gripper.urdf and franka_description/meshes/collision/hand.stl:
# the TCP is 0.1034 along the hand's z (panda_hand_tcp_joint), the finger joints 0.0584 (TCP z -0.045);
# hand.stl spans x +-0.0316, y -0.1040..0.1004, hand z -0.0259..0.0660, i.e. TCP z -0.1293..-0.0374 (its front
# face covers the fingers' sledges). A finger box is the rubber pad's collision box (17.5e-3 x 15.2e-3, inner face
# at finger y = 0, ending at finger z 45.25e-3 + 9.25e-3 = TCP z +0.0095) stretched back to the palm. Not modelled:
# the finger's base bulges outward (screw mount, 22e-3 wide, up to 26.5e-3 from the pad face, TCP z -0.044 to
# -0.024); an envelope that thick would rule out every grasp of a cup's rim with a finger inside.
PANDA_MAX_OPENING = 0.08
"""Largest distance (m) between the Panda's finger pads (two finger joints of 0.04 each)."""
PALM_EXTENTS = (0.0633, 0.2044, 0.0919)
"""Palm box size (m) along the TCP frame's x, y, z (bounding box of hand.stl)."""
PALM_Z = (-0.1293, -0.0374)
"""TCP-frame z range (m) of the palm box: its back and the front face the fingers stick out of."""
FINGER_WIDTH = 0.0175
"""Finger box size (m) along the TCP frame's x (the rubber pad's)."""
FINGER_THICKNESS = 0.0152
"""Finger box size (m) along the closing axis y, from the pad's inner face outward (the rubber pad's)."""
FINGER_Z = (-0.0374, 0.0095)
"""TCP-frame z range (m) of the finger boxes: from the palm's front face to the fingertip."""
PAD_Z = (-0.0090, 0.0095)
"""TCP-frame z range (m) of the rubber pads, the part of each finger that touches (below them the real fingers
recede, see ``grasp_check``)."""
DEFAULT_CLEARANCE = 0.002
"""Gap (m) between a finger's inner face and its contact point in the hand model."""

_PROBE = 1e-4  # m: how far beyond a surface point a probe is put to ask which side of the surface is solid
_MIN_WIDTH = 1e-3  # m: thinner "pairs" are a ray grazing an edge, not two opposite surfaces
_MAX_PRETEST_VERTICES = 400  # object vertices the pre-test looks at (a pre-test may miss collisions, never invent)
_PRETEST_CHUNK = 64  # candidates pre-tested together at first; each next chunk doubles, up to 16x (most may collide)
LIBRARY_FORMAT = 1
"""Version of the sampler's output, part of every library's hash: bump it when the same inputs sample otherwise."""


@dataclass(frozen=True)
class GraspSamplerConfig:
    """How ``sample_antipodal_grasps`` looks for grasps (part of the grasp library's cache key)."""

    friction: float = 0.4
    """Friction coefficient mu of the friction cones: the contact line may lean atan(mu) from each normal."""
    max_width: float = 0.075
    """Widest grasp (m): contact distance below this; plus twice ``clearance`` at most the hand's 0.08 opening."""
    rolls: int = 6
    """Approach directions tried per contact pair, evenly spaced about the closing axis (random phase per pair)."""
    depths: tuple[float, ...] = (0.0, 0.005, 0.01)
    """TCP offsets (m) along the approach beyond the contacts' midpoint tried per approach: positive = the object
    deeper between the fingers (contacts at TCP z = -depth); each within the fingers' z range (-0.0095..0.0374).
    Not deeper than 1 cm: below the pads the real fingers recede, and 2 cm deep grasps lifted 33 of 42 in the
    simulated check against 217 of 218 at 0-1 cm (``grasp_check``)."""
    surface_samples: int = 256
    """Surface points drawn per round (each tries one ray to the opposite side)."""
    max_rounds: int = 10
    """Rounds of ``surface_samples`` before giving up with fewer grasps than asked for."""
    clearance: float = DEFAULT_CLEARANCE
    """Gap (m) between each finger's inner face and its contact point in the collision model."""

    def __post_init__(self):
        object.__setattr__(self, "depths", tuple(float(d) for d in self.depths))
        if not self.friction > 0:
            raise ValueError(f"friction must be > 0, got {self.friction}")
        if not 0 <= self.clearance < 0.01:
            raise ValueError(f"clearance must be in [0, 0.01) m, got {self.clearance}")
        if not 0 < self.max_width <= PANDA_MAX_OPENING - 2 * self.clearance:
            raise ValueError(f"max_width must be in (0, {PANDA_MAX_OPENING} - 2 * clearance] m, got {self.max_width}")
        if self.rolls < 1:
            raise ValueError(f"rolls must be >= 1, got {self.rolls}")
        if not self.depths:
            raise ValueError("depths must name at least one depth")
        low, high = -FINGER_Z[1], -FINGER_Z[0]  # the contacts (TCP z = -depth) must lie along the finger pads
        if any(not low <= d < high for d in self.depths):
            raise ValueError(f"depths must each be in [{low}, {high}) m, got {self.depths}")
        if self.surface_samples < 1:
            raise ValueError(f"surface_samples must be >= 1, got {self.surface_samples}")
        if self.max_rounds < 1:
            raise ValueError(f"max_rounds must be >= 1, got {self.max_rounds}")


@dataclass(frozen=True, eq=False)
class GraspSet:
    """G parallel-jaw grasps: TCP poses, opening widths and contact points, in one frame (object or world)."""

    poses: np.ndarray
    """(G, 4, 4) float32 TCP poses (z = approach, y = closing axis)."""
    widths: np.ndarray
    """(G,) float32 distance (m) between the two contacts."""
    contacts: np.ndarray
    """(G, 2, 3) float32 contact points: on the -y finger, then on the +y finger."""

    def __post_init__(self):
        poses = np.asarray(self.poses, dtype=np.float32).reshape(-1, 4, 4)
        widths = np.asarray(self.widths, dtype=np.float32).reshape(-1)
        contacts = np.asarray(self.contacts, dtype=np.float32).reshape(-1, 2, 3)
        if not len(poses) == len(widths) == len(contacts):
            raise ValueError(f"poses, widths and contacts must be as many: {len(poses)}, {len(widths)}, "
                             f"{len(contacts)}")
        object.__setattr__(self, "poses", poses)
        object.__setattr__(self, "widths", widths)
        object.__setattr__(self, "contacts", contacts)

    def __len__(self) -> int:
        return len(self.widths)

    @classmethod
    def empty(cls) -> GraspSet:
        return cls(np.zeros((0, 4, 4)), np.zeros(0), np.zeros((0, 2, 3)))

    @classmethod
    def concatenate(cls, sets: Sequence[GraspSet]) -> GraspSet:
        if not sets:
            return cls.empty()
        return cls(np.concatenate([s.poses for s in sets]), np.concatenate([s.widths for s in sets]),
                   np.concatenate([s.contacts for s in sets]))

    def transformed(self, transform: np.ndarray) -> GraspSet:
        """The same grasps after the rigid motion ``transform`` (4x4), e.g. object frame -> world frame."""
        transform = np.asarray(transform, dtype=np.float64)
        rotation = transform[:3, :3]
        if transform.shape != (4, 4) or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5):
            raise ValueError("transform must be a rigid 4x4 transform (widths do not scale)")
        contacts = self.contacts.astype(np.float64) @ rotation.T + transform[:3, 3]
        return GraspSet(transform @ self.poses.astype(np.float64), self.widths, contacts)

    def subset(self, selection) -> GraspSet:
        """The grasps a boolean mask (G,) or integer indices select."""
        selection = np.asarray(selection)
        if selection.dtype == bool and selection.shape != (len(self),):
            raise ValueError(f"mask must have shape ({len(self)},), got {selection.shape}")
        return GraspSet(self.poses[selection], self.widths[selection], self.contacts[selection])


# --- the hand model ------------------------------------------------------------------------------------------------

def _box_centres(widths: np.ndarray, clearance: float) -> np.ndarray:
    """(G, 3, 3) centres in the TCP frame of the -y finger, +y finger and palm boxes for openings ``widths``."""
    widths = np.asarray(widths, dtype=np.float64).reshape(-1)
    centres = np.zeros((len(widths), 3, 3))
    finger_y = widths / 2 + clearance + FINGER_THICKNESS / 2
    centres[:, 0, 1], centres[:, 1, 1] = -finger_y, finger_y
    centres[:, :2, 2] = sum(FINGER_Z) / 2
    centres[:, 2, 2] = sum(PALM_Z) / 2
    return centres


def _box_extents() -> np.ndarray:
    """(3, 3) sizes of the -y finger, +y finger and palm boxes (axis-aligned in the TCP frame)."""
    finger = (FINGER_WIDTH, FINGER_THICKNESS, FINGER_Z[1] - FINGER_Z[0])
    return np.array([finger, finger, PALM_EXTENTS])


def hand_boxes(width: float, clearance: float = DEFAULT_CLEARANCE) -> list[tuple[np.ndarray, np.ndarray]]:
    """The hand model opened to ``width``: (extents (3,), 4x4 pose in the TCP frame) of the -y finger, the +y
    finger and the palm (fingers' inner faces ``clearance`` outside the contacts)."""
    boxes = []
    for extents, centre in zip(_box_extents(), _box_centres([width], clearance)[0], strict=True):
        transform = np.eye(4)
        transform[:3, 3] = centre
        boxes.append((extents, transform))
    return boxes


def _box_corners(poses: np.ndarray, widths: np.ndarray, clearance: float) -> np.ndarray:
    """(G, 3, 8, 3) corners of every hand box of every grasp, in the poses' frame."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T  # (8, 3)
    local = _box_centres(widths, clearance)[:, :, None, :] + signs[None, None] * _box_extents()[None, :, None] / 2
    poses = np.asarray(poses, dtype=np.float64)
    return np.einsum("gij,gbkj->gbki", poses[:, :3, :3], local) + poses[:, None, None, :3, 3]


def hand_lowest_z(poses: np.ndarray, widths: np.ndarray, clearance: float = DEFAULT_CLEARANCE) -> np.ndarray:
    """(G,) the lowest z of the hand boxes (every corner) of each grasp opened to ``widths``, in the poses' frame:
    the table test of a world-frame grasp."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    return _box_corners(poses, np.asarray(widths, dtype=np.float64).reshape(-1), clearance)[..., 2].min(axis=(1, 2))


def gripper_outline(pose: np.ndarray, width: float, clearance: float = DEFAULT_CLEARANCE) -> np.ndarray:
    """(7, 3) polyline of a "U" with a stem drawing the grasp in ``pose``'s frame: -y fingertip, -y finger base,
    palm centre, back of the palm, palm centre again, +y finger base, +y fingertip (along the fingers' inner
    faces)."""
    y = width / 2 + clearance
    tip, base, back = FINGER_Z[1], FINGER_Z[0], PALM_Z[0]
    local = np.array([[0, -y, tip], [0, -y, base], [0, 0, base], [0, 0, back], [0, 0, base], [0, y, base],
                      [0, y, tip]], dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    return local @ pose[:3, :3].T + pose[:3, 3]


def _box_probe_points(poses: np.ndarray, widths: np.ndarray, clearance: float) -> np.ndarray:
    """(C, 45, 3) corners, face centres and centre of the three hand boxes of each candidate, in its frame."""
    steps = np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij")).reshape(3, 27).T
    steps = steps[np.abs(steps).sum(axis=1) != 2]  # drop the edge midpoints: 8 corners + 6 face centres + centre
    local = _box_centres(widths, clearance)[:, :, None, :] + steps[None, None] * _box_extents()[None, :, None] / 2
    local = local.reshape(len(poses), -1, 3)
    return np.einsum("cij,ckj->cki", poses[:, :3, :3], local) + poses[:, None, :3, 3]


def _points_in_hand(points: np.ndarray, poses: np.ndarray, widths: np.ndarray, clearance: float) -> np.ndarray:
    """(C,) whether any of ``points`` lies strictly inside a hand box of each candidate."""
    local = np.matmul(points[None], poses[:, :3, :3]) - np.einsum("cji,cj->ci", poses[:, :3, :3],
                                                                   poses[:, :3, 3])[:, None]  # (C, P, 3)
    half = _box_extents() / 2 - 1e-6
    centres = _box_centres(widths, clearance)
    inside = np.zeros(len(poses), dtype=bool)
    for box in range(3):
        inside |= (np.abs(local - centres[:, None, box]) < half[box]).all(axis=2).any(axis=1)
    return inside


@cache
def _fcl_box(extents: tuple[float, float, float]):
    return fcl.Box(*extents)


def _hand_collides(manager: CollisionManager, pose: np.ndarray, width: float, clearance: float) -> bool:
    """Whether any of the three hand boxes at ``pose`` touches an object of ``manager`` (fingers first: the
    likeliest to touch). The boxes go to FCL as box primitives against the manager's FCL objects: the same test
    as ``in_collision_single`` with a box mesh, without converting that mesh to an FCL convex on every call
    (measured 2.4 s -> 0.3 s for 5678 grasps)."""
    for extents, local in hand_boxes(width, clearance):
        transform = pose @ local
        box = fcl.CollisionObject(_fcl_box(tuple(float(e) for e in extents)),
                                  fcl.Transform(transform[:3, :3], transform[:3, 3]))
        data = fcl.CollisionData()
        manager._manager.collide(box, data, fcl.defaultCollisionCallback)  # the manager's FCL broadphase
        if data.result.is_collision:
            return True
    return False


# --- geometry queries ----------------------------------------------------------------------------------------------

def _bodies(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    """The connected parts of ``mesh`` (convex decompositions are several parts; vertices merged first, since
    meshes loaded without processing repeat them)."""
    merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    merged.merge_vertices()
    return list(merged.split(only_watertight=False)) or [merged]


def _collision_manager(bodies: Sequence[trimesh.Trimesh]) -> CollisionManager:
    """One CollisionManager holding each mesh as its own object: trimesh makes a convex one an FCL convex solid,
    so a hand box wholly inside it still collides, and any other an FCL triangle mesh (its surface only)."""
    manager = CollisionManager()
    for index, body in enumerate(bodies):
        manager.add_object(str(index), body)
    return manager


class _Solids:
    """Inside/outside tests against the closed parts of a mesh (open parts bound no volume and are skipped)."""

    def __init__(self, bodies: Sequence[trimesh.Trimesh]):
        self.halfspaces = []  # (bounds (2, 3), normals (F, 3), offsets (F,)) per convex part: exact and cheap
        self.others = []  # closed non-convex parts: trimesh's ray-parity containment
        for body in bodies:
            if not body.is_watertight:
                continue
            if body.is_convex:
                keep = body.area_faces > 1e-12  # degenerate faces have no normal
                normals = body.face_normals[keep]
                offsets = np.einsum("fi,fi->f", normals, body.triangles[keep, 0])
                self.halfspaces.append((body.bounds, normals, offsets))
            else:
                self.others.append(body)

    @property
    def empty(self) -> bool:
        return not (self.halfspaces or self.others)

    def inside(self, points: np.ndarray) -> np.ndarray:
        result = np.zeros(len(points), dtype=bool)
        if not len(points):
            return result
        for bounds, normals, offsets in self.halfspaces:
            near = np.flatnonzero(((points > bounds[0]) & (points < bounds[1])).all(axis=1))
            result[near] |= (points[near] @ normals.T - offsets).max(axis=1) < -_PROBE / 100
        for body in self.others:
            near = np.flatnonzero(((points > body.bounds[0]) & (points < body.bounds[1])).all(axis=1))
            if len(near):
                result[near] |= body.contains(points[near])
        return result


def _some_vertices(mesh: trimesh.Trimesh) -> np.ndarray:
    """At most about ``2 * _MAX_PRETEST_VERTICES`` of the mesh's distinct vertices (every k-th)."""
    vertices = np.unique(np.asarray(mesh.vertices, dtype=np.float64), axis=0)
    return vertices[:: max(1, len(vertices) // _MAX_PRETEST_VERTICES)]


class _Obstacles:
    """The hand's collision tests against some meshes: an exact one (FCL, per pose) and a vectorised pre-test.
    Each connected part is its own FCL object, and the pre-test treats closed parts as solids."""

    def __init__(self, meshes: Sequence[trimesh.Trimesh]):
        bodies = [body for mesh in meshes for body in _bodies(mesh)]
        self.solids = _Solids(bodies)
        self.manager = _collision_manager(bodies)
        self.vertices = np.concatenate([_some_vertices(mesh) for mesh in meshes]) if meshes else np.zeros((0, 3))

    def surely_collide(self, poses: np.ndarray, widths: np.ndarray, clearance: float) -> np.ndarray:
        """(C,) True where a vertex of a mesh is inside a hand box, or a corner, face centre or centre of a hand
        box inside a closed part (sure collisions: it may miss some, never invents one)."""
        result = _points_in_hand(self.vertices, poses, widths, clearance)
        rest = np.flatnonzero(~result)
        if self.solids.empty or not len(rest):
            return result
        probes = _box_probe_points(poses[rest], widths[rest], clearance)
        result[rest] = self.solids.inside(probes.reshape(-1, 3)).reshape(probes.shape[:2]).any(axis=1)
        return result

    def collides(self, pose: np.ndarray, width: float, clearance: float) -> bool:
        return _hand_collides(self.manager, pose, width, clearance)


def _sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(count, 3) area-uniform surface points and their faces' outward normals (own sampler: only ``rng``)."""
    areas = mesh.area_faces
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    u, v = rng.random((2, count))
    flip = u + v > 1  # fold the unit square onto the triangle
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    triangles = mesh.triangles[faces]
    points = triangles[:, 0] + u[:, None] * (triangles[:, 1] - triangles[:, 0]) + v[:, None] * (
        triangles[:, 2] - triangles[:, 0])
    return points, mesh.face_normals[faces]


def _opposite_contacts(mesh: trimesh.Trimesh, solids: _Solids, points: np.ndarray,
                       normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For surface points, where a ray cast inward along -normal leaves the object: (rows of ``points`` that
    have one (R,), their opposite contacts (R, 3), those contacts' outward normals (R, 3)). The exit is the first
    hit on a face turned along the ray whose far side is outside every closed part, so that with overlapping or
    touching convex parts the ray crosses the inner faces to the outer surface; rays that miss (open meshes)
    have none."""
    directions = -normals
    origins = points + _PROBE * directions  # just inside, past the starting face
    faces, rays, hits = mesh.ray.intersects_id(origins, directions, multiple_hits=True,
                                               return_locations=True)
    faces, rays, hits = np.asarray(faces, dtype=np.int64), np.asarray(rays, dtype=np.int64), np.asarray(hits)
    if not len(rays):
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3))
    hit_normals = mesh.face_normals[faces]
    leaving = np.einsum("hi,hi->h", hit_normals, directions[rays]) > 0
    faces, rays, hits, hit_normals = faces[leaving], rays[leaving], hits[leaving], hit_normals[leaving]
    outside = ~solids.inside(hits + _PROBE * directions[rays])
    rays, hits, hit_normals = rays[outside], hits[outside], hit_normals[outside]
    distance = np.einsum("hi,hi->h", hits - origins[rays], directions[rays])
    order = np.lexsort((distance, rays))
    rays, first = np.unique(rays[order], return_index=True)
    return rays, hits[order][first], hit_normals[order][first]


def _antipodal_pairs(mesh: trimesh.Trimesh, solids: _Solids, points: np.ndarray, normals: np.ndarray,
                     config: GraspSamplerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) contacts a and (P, 3) opposite contacts b of the pairs within both friction cones and the width."""
    # a point on a face hidden inside another part (the shared cut faces of a convex decomposition) is no contact
    exterior = ~solids.inside(points + _PROBE * normals)
    points, normals = points[exterior], normals[exterior]
    rows, opposite, opposite_normals = _opposite_contacts(mesh, solids, points, normals)
    a, a_normals = points[rows], normals[rows]
    line = opposite - a
    width = np.linalg.norm(line, axis=1)
    line = line / np.maximum(width, 1e-12)[:, None]
    cos_cone = 1 / np.sqrt(1 + config.friction**2)  # cos(atan(mu))
    within_cones = (np.einsum("pi,pi->p", line, -a_normals) >= cos_cone) & (
        np.einsum("pi,pi->p", line, opposite_normals) >= cos_cone)
    keep = within_cones & (width > _MIN_WIDTH) & (width < config.max_width)
    return a[keep], opposite[keep]


def _perpendicular_basis(axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (P, 3) each, completing the unit ``axes`` to right-handed orthonormal frames."""
    helper = np.eye(3)[np.argmin(np.abs(axes), axis=1)]  # the coordinate axis least parallel to each
    first = np.cross(axes, helper)
    first /= np.linalg.norm(first, axis=1, keepdims=True)
    return first, np.cross(axes, first)


def _candidate_grasps(a: np.ndarray, b: np.ndarray, config: GraspSamplerConfig,
                      rng: np.random.Generator) -> tuple[GraspSet, np.ndarray]:
    """Every roll x depth hand pose for each contact pair (a -> b is the closing axis +y), and each one's pair."""
    width = np.linalg.norm(b - a, axis=1)
    closing = (b - a) / width[:, None]
    first, second = _perpendicular_basis(closing)
    phase = rng.uniform(0, 2 * np.pi / config.rolls, size=len(a))
    angles = phase[:, None] + 2 * np.pi * np.arange(config.rolls) / config.rolls  # (P, R)
    approach = np.cos(angles)[..., None] * first[:, None] + np.sin(angles)[..., None] * second[:, None]
    depths = np.asarray(config.depths)
    pairs, rolls, count = len(a), config.rolls, len(depths)
    approach = np.broadcast_to(approach[:, :, None], (pairs, rolls, count, 3)).reshape(-1, 3)
    closing_all = np.repeat(closing, rolls * count, axis=0)
    midpoint = np.repeat((a + b) / 2, rolls * count, axis=0)
    poses = np.zeros((len(approach), 4, 4))
    poses[:, :3, 0] = np.cross(closing_all, approach)
    poses[:, :3, 1] = closing_all
    poses[:, :3, 2] = approach
    poses[:, :3, 3] = midpoint + np.tile(depths, pairs * rolls)[:, None] * approach
    poses[:, 3, 3] = 1
    contacts = np.repeat(np.stack([a, b], axis=1), rolls * count, axis=0)
    candidates = GraspSet(poses, np.repeat(width, rolls * count), contacts)
    return candidates, np.repeat(np.arange(pairs), rolls * count)


def _diverse_order(pair: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An order of the candidates that visits one random candidate of every pair before a second of any."""
    keys = rng.random(len(pair))
    by_pair = np.lexsort((keys, pair))
    starts = np.searchsorted(pair[by_pair], pair[by_pair])  # pair is sorted ascending in by_pair
    rank = np.empty(len(pair), dtype=np.int64)
    rank[by_pair] = np.arange(len(pair)) - starts
    return np.lexsort((keys, rank))


def _collision_free(obstacles: _Obstacles, candidates: GraspSet, order: np.ndarray, needed: int,
                    clearance: float) -> np.ndarray:
    """Indices of up to ``needed`` candidates, taken in ``order``, whose hand does not touch the object (pre-tested
    a chunk at a time, so that the work stops with the last grasp needed)."""
    poses = candidates.poses.astype(np.float64)
    widths = candidates.widths.astype(np.float64)
    accepted: list[int] = []
    start, chunk_size = 0, _PRETEST_CHUNK
    while start < len(order):
        chunk = order[start:start + chunk_size]
        start, chunk_size = start + chunk_size, min(chunk_size * 2, 16 * _PRETEST_CHUNK)  # most collide: grow
        for index in chunk[~obstacles.surely_collide(poses[chunk], widths[chunk], clearance)]:
            if not obstacles.collides(poses[index], float(widths[index]), clearance):
                accepted.append(int(index))
                if len(accepted) == needed:
                    return np.asarray(accepted, dtype=np.int64)
    return np.asarray(accepted, dtype=np.int64)


def sample_antipodal_grasps(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator,
                            config: GraspSamplerConfig = GraspSamplerConfig()) -> GraspSet:
    """Up to ``count`` collision-free antipodal Panda grasps on ``mesh`` (its frame), fewer when ``max_rounds``
    rounds find no more (none for an object too wide for the hand). Each round draws surface points, casts a ray
    inward from each to the opposite surface, keeps the pairs within both friction cones and ``max_width``, and
    tries every roll x depth hand pose per pair, one pose of every pair before a second of any (spread over the
    surface). Deterministic for a given ``rng`` state. Works on open meshes (rays may miss) and on several
    overlapping or touching parts in one mesh."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    if count == 0 or len(mesh.faces) == 0 or not mesh.area > 0:
        return GraspSet.empty()
    obstacles = _Obstacles([mesh])
    found: list[GraspSet] = []
    total = 0
    for _ in range(config.max_rounds):
        points, normals = _sample_surface(mesh, config.surface_samples, rng)
        a, b = _antipodal_pairs(mesh, obstacles.solids, points, normals, config)
        if not len(a):
            continue
        candidates, pair = _candidate_grasps(a, b, config, rng)
        order = _diverse_order(pair, rng)
        accepted = _collision_free(obstacles, candidates, order, count - total, config.clearance)
        found.append(candidates.subset(accepted))
        total += len(accepted)
        if total >= count:
            break
    return GraspSet.concatenate(found)


# --- the cached library --------------------------------------------------------------------------------------------

def _library_digest(mesh: trimesh.Trimesh, count: int, seed: int, config: GraspSamplerConfig) -> str:
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    settings = {"format": LIBRARY_FORMAT, "count": int(count), "seed": int(seed), "config": dataclasses.asdict(config)}
    digest.update(json.dumps(settings, sort_keys=True).encode())
    return digest.hexdigest()[:16]


def library_path(key: str, mesh: trimesh.Trimesh, count: int, seed: int,
                 config: GraspSamplerConfig = GraspSamplerConfig(), cache: Path | None = None) -> Path:
    """Where ``grasp_library`` keeps this library: ``<key>-<hash of mesh, count, seed, config>.npz``."""
    if cache is None:
        from sugar_envs.cache import cache_dir

        cache = cache_dir() / "grasps"
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", key).strip("._") or "object"
    return Path(cache) / f"{name}-{_library_digest(mesh, count, seed, config)}.npz"


def _save_library(path: Path, grasps: GraspSet, digest: str) -> None:
    """Write through a temporary file in the same folder and rename it: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            np.savez(file, poses=grasps.poses, widths=grasps.widths, contacts=grasps.contacts,
                     digest=np.array(digest))
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _load_library(path: Path, digest: str) -> GraspSet:
    with np.load(path, allow_pickle=False) as data:
        if str(data["digest"]) != digest:
            raise ValueError(f"digest {data['digest']} != {digest}")
        return GraspSet(data["poses"], data["widths"], data["contacts"])


def grasp_library(key: str, mesh: trimesh.Trimesh, count: int, seed: int,
                  config: GraspSamplerConfig = GraspSamplerConfig(), cache: Path | None = None) -> GraspSet:
    """The object's grasps in its own frame: read from ``cache`` (default ``cache_dir() / "grasps"``) or sampled
    (``sample_antipodal_grasps`` with ``np.random.default_rng(seed)``) and written there. A changed mesh, count,
    seed or config is another file; an unreadable file is sampled again, with a warning."""
    path = library_path(key, mesh, count, seed, config, cache)
    digest = _library_digest(mesh, count, seed, config)  # also inside the file: a renamed file is not trusted
    if path.exists():
        try:
            return _load_library(path, digest)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            warnings.warn(f"grasp library {path} is unreadable ({error}); sampling it again", stacklevel=2)
    grasps = sample_antipodal_grasps(mesh, count, np.random.default_rng(seed), config)
    _save_library(path, grasps, digest)
    return grasps


# --- scenes --------------------------------------------------------------------------------------------------------

def collision_free_in_scene(grasps_world: GraspSet, scene_meshes: Sequence[trimesh.Trimesh], table_z: float = 0.0,
                            table_clearance: float = 0.002, clearance: float = DEFAULT_CLEARANCE) -> np.ndarray:
    """(G,) True where the hand at that world-frame grasp touches none of ``scene_meshes`` (world frame, the
    grasped object included) and every corner of every hand box is above ``table_z + table_clearance``.
    ``clearance`` must be the library's ``GraspSamplerConfig.clearance``. Each mesh is one FCL object (a convex one
    solid, any other its surface: splitting meshes into parts costs more than it finds here)."""
    poses = grasps_world.poses.astype(np.float64)
    widths = grasps_world.widths.astype(np.float64)
    free = hand_lowest_z(poses, widths, clearance) > table_z + table_clearance
    if not free.any() or not scene_meshes:
        return free
    # no vectorised pre-test here: against a whole scene's vertices it cost more than the exact FCL checks it
    # saved (measured: same labels, 10-45% faster without it)
    manager = _collision_manager(list(scene_meshes))  # each mesh one FCL object
    for index in np.flatnonzero(free):
        free[index] = not _hand_collides(manager, poses[index], float(widths[index]), clearance)
    return free


def label_points(xyz: np.ndarray, instance_id: np.ndarray, grasps_by_instance: dict[int, GraspSet],
                 max_distance: float = 0.03) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point grasp labels: each point of an instance with grasps gets the grasp of that same instance with a
    contact point nearest to it (contacts lie on the surface like the points; the TCP is inside the object, as
    far from the surface as the object is thick), none beyond ``max_distance``. Returns (valid (N,) bool, index
    (N,) int32 into the concatenation of ``grasps_by_instance``'s grasps in sorted instance order, -1 where not
    valid, poses (G_total, 4, 4) float32 of that concatenation). Points of instance 0 (table/background) are never
    labelled (grasps given for it still count in the concatenation)."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    instance_id = np.asarray(instance_id).reshape(-1)
    if len(instance_id) != len(xyz):
        raise ValueError(f"xyz and instance_id must be as many: {len(xyz)} != {len(instance_id)}")
    index = np.full(len(xyz), -1, dtype=np.int32)
    ordered = sorted(grasps_by_instance)
    offset = 0
    for instance in ordered:
        grasps = grasps_by_instance[instance]
        rows = np.flatnonzero(instance_id == instance)
        if instance != 0 and len(grasps) and len(rows):
            tree = cKDTree(grasps.contacts.reshape(-1, 3).astype(np.float64))
            distance, nearest = tree.query(xyz[rows], distance_upper_bound=max_distance)
            close = np.isfinite(distance)  # beyond the bound the tree answers inf
            index[rows[close]] = offset + nearest[close] // 2
        offset += len(grasps)
    poses = GraspSet.concatenate([grasps_by_instance[i] for i in ordered]).poses
    return index >= 0, index, poses
