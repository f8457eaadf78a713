"""Pose-only feasibility of a reconstruction, checked before the front end runs.

Whether a view can get a metric scale is partly decided by the poses alone: scale recovery (paper §III-B)
triangulates the matches of each view with one partner, so every view needs at least one partner whose

* viewing direction, baseline and rectification the two-view stereo front end accepts (``--frontend stereo``:
  the same gates as :func:`mg_factor.frontends.stereo.rectify_pair`, which uses only K, image size and poses);
* image overlaps this view's at their common depth (``StereoConfig.min_overlap``);
* baseline is not near pure rotation (``ScaleConfig.min_baseline_ratio`` of the typical depth) and whose rays
  meet at the common point under at least ``ScaleConfig.min_triangulation_angle_deg``.

A view without such a partner fails scale recovery after the whole front end has run (minutes); this module
finds it in milliseconds and says which gate failed for the view's best candidate and what to try.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from mg_factor.errors import DegenerateError
from mg_factor.types import Scene


@dataclass(frozen=True)
class PairCheck:
    """One unordered pair: ``problem`` is '' when usable, else the failed gate in words."""

    a: int
    b: int
    view_angle_deg: float
    ray_angle_deg: float
    problem: str


def ray_angle_deg(scene: Scene, a: int, b: int, depth_m: float) -> float:
    """Angle between the two cameras' rays to the point at ``depth_m`` on the mean optical axis, degrees."""
    va, vb = scene.views[a], scene.views[b]
    ca, cb = va.center_world, vb.center_world
    z = va.T_world_cam[:3, 2] + vb.T_world_cam[:3, 2]
    z = z / max(np.linalg.norm(z), 1e-12)
    X = 0.5 * (ca + cb) + depth_m * z
    ra, rb = X - ca, X - cb
    c = float(ra @ rb / max(np.linalg.norm(ra) * np.linalg.norm(rb), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def check_pair(scene: Scene, a: int, b: int, stereo, scale, frontend: str = "stereo") -> PairCheck:
    """Pose-only gates of one pair (``stereo``: StereoConfig, ``scale``: ScaleConfig)."""
    from mg_factor.frontends.stereo import nominal_depth, overlap_fraction, rectify_pair
    from mg_factor.scale import baseline_problem

    va, vb = scene.views[a], scene.views[b]
    view_angle = math.degrees(math.acos(float(np.clip(va.T_world_cam[:3, 2] @ vb.T_world_cam[:3, 2], -1, 1))))
    z_nom = nominal_depth(va, vb, stereo.depth_range_m)
    ray = ray_angle_deg(scene, a, b, z_nom)
    problem = ""
    if frontend == "stereo":
        g = rectify_pair(scene, a, b, stereo)
        problem = g if isinstance(g, str) else ""
    if not problem:
        ov = min(overlap_fraction(va, vb, z_nom), overlap_fraction(vb, va, z_nom))
        if ov < stereo.min_overlap:
            problem = f"only {ov:.0%} of the images overlap at their common depth {z_nom:.2f} m (< {stereo.min_overlap:g})"
    if not problem:
        problem = baseline_problem(scene, a, b, scale)
    if not problem and ray < scale.min_triangulation_angle_deg:
        problem = (f"rays meet at only {ray:.1f} deg at the common point {z_nom:.2f} m away (scale recovery needs "
                   f">= {scale.min_triangulation_angle_deg:g} deg): baseline too short for this depth")
    if not problem and frontend == "mvs":
        from mg_factor.datasets.sampling import NeighbourConfig

        widest = NeighbourConfig().max_triangulation_angle_deg
        if ray > widest:
            problem = (f"rays meet at {ray:.0f} deg at the common point (> {widest:g}, the multi-view stereo front "
                       f"end's widest neighbour): the surfaces look too different to match")
    return PairCheck(a, b, view_angle, ray, problem)


def check_pose_feasibility(scene: Scene, stereo, scale, frontend: str = "stereo",
                           extra_tips: tuple = ()) -> list[PairCheck]:
    """All pair checks; raises DegenerateError naming each view that has no usable partner, the gate its
    closest candidate failed, and what to try (``extra_tips``: capture-specific options, tried first).
    Returns the checks of every pair otherwise."""
    n = len(scene)
    checks = [check_pair(scene, a, b, stereo, scale, frontend) for a, b in itertools.combinations(range(n), 2)]
    lonely = [k for k in range(n) if not any(not c.problem and k in (c.a, c.b) for c in checks)]
    if not lonely:
        return checks
    names = [v.name for v in scene.views]
    parts, wide = [], []
    for k in lonely:
        mine = [c for c in checks if k in (c.a, c.b)]
        best = min(mine, key=lambda c: c.view_angle_deg)  # the candidate closest in viewing direction
        other = names[best.b if best.a == k else best.a]
        parts.append(f"'{names[k]}' (closest candidate '{other}': {best.problem})")
        if "max_view_angle_deg" in best.problem:
            wide.append(best.view_angle_deg)
    tips = list(extra_tips)
    if frontend == "stereo" and _has_partners(scene, lonely, stereo, scale, "mvs"):
        tips.append("--frontend mvs (multi-view plane sweep: no rectification, so it matches these views)")
    if wide:
        tips.append(f"--max-view-angle {math.ceil(max(wide)) + 1} (stereo degrades beyond about 45 deg)")
    tips.append("--view-ids with views between these" if n > 2 else "--view-ids of two views closer together")
    tips.append("more --views or another --seed")
    raise DegenerateError(f"pose check before the front end: view(s) {', '.join(parts)} have no partner view that "
                          f"can give them a metric scale; try {'; or '.join(tips)}")


def _has_partners(scene: Scene, views, stereo, scale, frontend: str) -> bool:
    """Whether each of ``views`` has a usable partner under ``frontend``'s gates."""
    n = len(scene)
    return all(any(not check_pair(scene, min(k, j), max(k, j), stereo, scale, frontend).problem
                   for j in range(n) if j != k) for k in views)

