"""GraspNet parallel-jaw gripper: the GraspGroup array, the gripper frame, collision boxes and grasp NMS.

Array layout (graspnetAPI ``GraspGroup.grasp_group_array``), one row of 17 float64 per grasp::

    [score, width, height, depth, R (3x3, row-major: R.reshape(-1)), t (3), object_id]

Frame conventions (graspnetAPI ``Grasp`` and ``utils.eval_utils``), all lengths in metres:

* ``R`` maps gripper coordinates to the cloud's (world) frame; its columns are the gripper axes:
  x = approach direction (from the palm towards the object), y = closing direction (the fingers sit at
  y = -width/2 and +width/2 and move towards y = 0), z = x cross y (the finger 'height' direction).
* ``t`` is the grasp point; a world point p has gripper coordinates ``(p - t) @ R``.
* The fingertips are at x = ``depth``, the palm at x = -``depth_base`` (0.02). graspnetAPI evaluates a
  grasp by closing dex-net's jaws along y on the line through ``t + depth * R[:, 0]`` (the fingertip line),
  so an antipodal contact pair with midpoint ``c`` is written with ``t = c - depth * x``.
* Collision boxes (``collision_detection``, height 0.02, finger width 0.01), in gripper coordinates::

      left finger   -depth_base < x < depth,          -(w/2 + fw) < y < -w/2,    |z| < h/2
      right finger  -depth_base < x < depth,            w/2 < y < w/2 + fw,      |z| < h/2
      palm          -(depth_base + fw) < x < -depth_base, -(w/2 + fw) < y < w/2 + fw, |z| < h/2
      inner region  -depth_base < x < depth,          -w/2 <= y <= w/2,          |z| < h/2

  A grasp collides when any obstacle point lies in a finger or the palm; it is *empty* when fewer than
  ``empty_thresh`` (10) points lie in the inner region.
* NMS (graspnetAPI ``GraspGroup.nms`` -> ``grasp_nms.nms_grasp``): greedy in descending score; a grasp is
  suppressed when an already kept grasp is within 0.03 m (translation distance) *and* 30 degrees (geodesic
  angle of R_kept^T R) of it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

from mg_factor.errors import InputError

GRASP_ARRAY_LEN = 17
EMPTY = np.zeros((0, GRASP_ARRAY_LEN), np.float64)


@dataclass(frozen=True)
class GripperGeometry:
    """GraspNet gripper dimensions (graspnetAPI ``eval_utils.collision_detection``), metres."""

    height: float = 0.02
    """Finger extent along the gripper z axis (default 0.02)."""
    depth_base: float = 0.02
    """Distance from the grasp point back to the palm along -x (default 0.02)."""
    finger_width: float = 0.01
    """Finger (and palm) thickness (default 0.01)."""
    max_width: float = 0.1
    """Largest opening width (default 0.1; graspnetAPI's evaluation clips widths to it)."""
    depths: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04)
    """Depths a generator may choose from (GraspNet's labels use 0.01-0.04)."""


def grasp_rows(score, width, depth, R, t, object_id, height: float = 0.02) -> np.ndarray:
    """Assemble an N x 17 GraspGroup array from per-grasp fields (scalars broadcast)."""
    R = np.asarray(R, np.float64).reshape(-1, 3, 3)
    t = np.asarray(t, np.float64).reshape(-1, 3)
    n = len(R)
    g = np.zeros((n, GRASP_ARRAY_LEN), np.float64)
    g[:, 0] = score
    g[:, 1] = width
    g[:, 2] = height
    g[:, 3] = depth
    g[:, 4:13] = R.reshape(n, 9)
    g[:, 13:16] = t
    g[:, 16] = object_id
    return g


def rotations(g: np.ndarray) -> np.ndarray:
    return g[:, 4:13].reshape(-1, 3, 3)


def to_gripper(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Gripper coordinates ``(p - t) @ R`` of world points (graspnetAPI's transform)."""
    return (points - t) @ R


def region_masks(q: np.ndarray, width: float, depth: float, geom: GripperGeometry = GripperGeometry()):
    """(left, right, palm, inner) boolean masks of gripper-frame points ``q`` (..., 3)."""
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    fw, db, h2, w2 = geom.finger_width, geom.depth_base, geom.height / 2, width / 2
    zin = (z > -h2) & (z < h2)
    xin = (x > -db) & (x < depth)
    left = zin & xin & (y > -(w2 + fw)) & (y < -w2)
    right = zin & xin & (y < w2 + fw) & (y > w2)
    palm = zin & (y > -(w2 + fw)) & (y < w2 + fw) & (x > -(db + fw)) & (x < -db)
    inner = zin & xin & (y >= -w2) & (y <= w2)
    return left, right, palm, inner


def box_corners(width: float, depth: float, geom: GripperGeometry = GripperGeometry()) -> np.ndarray:
    """24 x 3 corners of the two fingers and the palm in gripper coordinates (for half-space tests)."""
    fw, db, h2, w2 = geom.finger_width, geom.depth_base, geom.height / 2, width / 2
    boxes = [((-db, depth), (-(w2 + fw), -w2)), ((-db, depth), (w2, w2 + fw)),
             ((-(db + fw), -db), (-(w2 + fw), w2 + fw))]
    out = [(x, y, z) for (xs, ys) in boxes for x in xs for y in ys for z in (-h2, h2)]
    return np.asarray(out, np.float64)


def below_plane(grasps: np.ndarray, plane: Optional[np.ndarray], geom: GripperGeometry = GripperGeometry(),
                margin: float = 0.0) -> np.ndarray:
    """True where a finger or the palm reaches below ``plane`` = (n, d) with n.p + d = 0 and n pointing to
    the free side (e.g. the table top, normal up). Boxes are convex, so testing their corners is exact."""
    if plane is None or len(grasps) == 0:
        return np.zeros(len(grasps), bool)
    n, d = np.asarray(plane[:3], float), float(plane[3])
    R = rotations(grasps)
    out = np.zeros(len(grasps), bool)
    for k, g in enumerate(grasps):
        c = box_corners(g[1], g[3], geom) @ R[k].T + g[13:16]
        out[k] = np.min(c @ n + d) < -margin
    return out


def check_against_points(grasps: np.ndarray, points: np.ndarray, geom: GripperGeometry = GripperGeometry(),
                         tree: Optional[cKDTree] = None, height: Optional[float] = None):
    """Per grasp: the number of obstacle points inside the fingers / palm and inside the closing region.

    Returns (n_collide, n_inner) as int arrays. ``height`` overrides ``geom.height`` (default: geometry).
    """
    n = len(grasps)
    n_col, n_in = np.zeros(n, np.int64), np.zeros(n, np.int64)
    if n == 0 or len(points) == 0:
        return n_col, n_in
    if height is not None:
        geom = GripperGeometry(height, geom.depth_base, geom.finger_width, geom.max_width, geom.depths)
    tree = tree if tree is not None else cKDTree(points)
    R = rotations(grasps)
    t = grasps[:, 13:16]
    w, d = grasps[:, 1], grasps[:, 3]
    x0 = -(geom.depth_base + geom.finger_width)
    centre = t + R[:, :, 0] * ((x0 + d) / 2)[:, None]
    radius = 0.5 * np.sqrt((d - x0) ** 2 + (w + 2 * geom.finger_width) ** 2 + geom.height ** 2) + 1e-9
    cand = tree.query_ball_point(centre, radius, workers=-1)
    for k in range(n):
        idx = cand[k]
        if not idx:
            continue
        q = to_gripper(points[idx], R[k], t[k])
        left, right, palm, inner = region_masks(q, w[k], d[k], geom)
        n_col[k] = int(np.count_nonzero(left | right | palm))
        n_in[k] = int(np.count_nonzero(inner))
    return n_col, n_in


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle(s) between rotations, radians (broadcasts over leading dimensions)."""
    tr = np.einsum("...ji,...ji->...", Ra, Rb)
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))


def nms(grasps: np.ndarray, translation_m: float = 0.03, rotation_rad: float = np.deg2rad(30.0)) -> np.ndarray:
    """Indices of the grasps kept by graspnetAPI-style NMS, in descending score (ties: input order)."""
    n = len(grasps)
    if n == 0:
        return np.zeros(0, np.int64)
    if translation_m < 0 or rotation_rad < 0:
        raise InputError("nms: translation and rotation thresholds must be >= 0")
    order = np.argsort(-grasps[:, 0], kind="stable")
    t = grasps[:, 13:16]
    R = rotations(grasps)
    # every suppressing pair at once: the k-d tree's pairs within the distance (both directions: the tests
    # are symmetric, bit for bit), then one greedy pass (NumPy tests per kept grasp: 2-5x slower, docs/grasps.md)
    pairs = cKDTree(t).query_pairs(translation_m, output_type="ndarray") if translation_m > 0 else np.zeros((0, 2), int)
    a, b = pairs[:, 0], pairs[:, 1]
    # strict '<' on both, as nms_grasp compares distances against its thresholds
    close = (np.linalg.norm(t[b] - t[a], axis=1) < translation_m) & (rotation_angle(R[a], R[b]) < rotation_rad)
    src, dst = np.r_[a[close], b[close]], np.r_[b[close], a[close]]
    by_src = np.argsort(src, kind="stable")
    dst = dst[by_src]
    ptr = np.r_[0, np.cumsum(np.bincount(src, minlength=n))]
    suppressed = np.zeros(n, bool)
    kept = []
    for i in order:
        if suppressed[i]:
            continue
        kept.append(i)
        suppressed[dst[ptr[i]:ptr[i + 1]]] = True
    return np.asarray(kept, np.int64)
