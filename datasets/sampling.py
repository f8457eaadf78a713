"""Coverage-oriented view sampling with mild randomness (paper §IV-A: N = 5 views per GraspNet scene).

Each candidate view is described by its viewing direction (optical axis in the world) and its camera
centre. Views are chosen by randomised farthest-point sampling under the distance

    d(a, b) = angle(z_a, z_b) [rad]  +  centre_weight * |c_a - c_b| / spread,

where ``spread`` is the RMS distance of all candidate centres from their mean (so the two terms are
commensurate whatever the capture's size). The first view is drawn at random; each further view is
drawn uniformly among the candidates whose distance to the chosen set is within ``jitter`` (relative)
of the current maximum -- exact farthest-point sampling when ``jitter = 0``. Seeded, so reproducible.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mg_factor.errors import InputError


@dataclass(frozen=True)
class SamplingConfig:
    """Coverage view sampling."""

    n_views: int = 5
    """Number of views to pick (paper: 5 on GraspNet)."""
    seed: int = 0
    """Random seed of the start view and the jitter draws (default 0)."""
    jitter: float = 0.15
    """Candidates within this relative margin of the farthest distance are equally likely (default 0.15)."""
    centre_weight: float = 1.0
    """Weight of the normalised camera-centre distance against the viewing-direction angle (default 1)."""


def pose_distances(T_world_cams: Sequence[np.ndarray], centre_weight: float = 1.0) -> np.ndarray:
    """Symmetric matrix of the coverage distance between all pairs of poses."""
    T = np.asarray(T_world_cams, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"view sampling: poses have shape {T.shape}, expected Nx4x4")
    z = T[:, :3, 2] / np.linalg.norm(T[:, :3, 2], axis=1, keepdims=True)
    ang = np.arccos(np.clip(z @ z.T, -1.0, 1.0))
    c = T[:, :3, 3]
    spread = float(np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, axis=1))))
    dc = np.linalg.norm(c[:, None] - c[None], axis=-1) / spread if spread > 1e-12 else np.zeros_like(ang)
    return ang + centre_weight * dc


def sample_coverage_views(T_world_cams: Sequence[np.ndarray], config: SamplingConfig = SamplingConfig()) -> list[int]:
    """Indices (ascending) of ``config.n_views`` poses spread over viewing directions and positions."""
    n = len(T_world_cams)
    if config.n_views < 1:
        raise InputError(f"view sampling: n_views must be >= 1, got {config.n_views}")
    if config.n_views > n:
        raise InputError(f"view sampling: asked for {config.n_views} views, only {n} are available")
    if not 0 <= config.jitter < 1:
        raise InputError(f"view sampling: jitter must be in [0, 1), got {config.jitter}")
    D = pose_distances(T_world_cams, config.centre_weight)
    rng = np.random.default_rng(config.seed)
    chosen = [int(rng.integers(n))]
    dmin = D[chosen[0]].copy()
    while len(chosen) < config.n_views:
        dmin[chosen] = -np.inf
        best = dmin.max()
        cand = np.flatnonzero(dmin >= (1.0 - config.jitter) * best) if best > 0 else np.flatnonzero(dmin > -np.inf)
        k = int(rng.choice(cand))
        chosen.append(k)
        dmin = np.minimum(dmin, D[k])
    return sorted(chosen)


def min_pairwise_distance(T_world_cams: Sequence[np.ndarray], idx: Sequence[int], centre_weight: float = 1.0) -> float:
    """Smallest coverage distance between two of the selected poses (larger = better spread)."""
    D = pose_distances([T_world_cams[i] for i in idx], centre_weight)
    return float(D[~np.eye(len(idx), dtype=bool)].min()) if len(idx) > 1 else float("inf")


def choose_view_ids(loader, view_ids=None, n_views: int = 5, seed: int = 0, jitter: float = SamplingConfig.jitter) -> list:
    """Explicit ``view_ids`` (checked against what has images), else ``n_views`` coverage-sampled ids
    (all of them when fewer are available). With GraspNet camera='both' the ids are plain ints and each
    stands for its RealSense and Kinect views (sampled on the Kinect poses)."""
    if view_ids is not None:
        loader.check_view_ids(list(view_ids))
        return list(view_ids)
    ids = loader.view_ids()
    if ids and isinstance(ids[0], tuple):  # GraspNet camera='both'
        ints = sorted({i for _, i in ids})
        poses = [loader.T_world_cam(("kinect", i)) for i in ints]
    else:
        ints, poses = list(ids), loader.poses(ids)
    if len(ints) <= n_views:
        return ints
    return [ints[k] for k in sample_coverage_views(poses, SamplingConfig(n_views=n_views, seed=seed, jitter=jitter))]


# --------------------------------------------------------------------------- multi-view stereo neighbours
@dataclass(frozen=True)
class NeighbourConfig:
    """Neighbour selection for multi-view stereo, from the known poses and intrinsics only (no image work)."""

    max_neighbours: int = 4
    """Neighbours kept per reference view, best score first (default 4)."""
    min_triangulation_angle_deg: float = 2.0
    """Pairs whose rays meet at the scene point under a smaller angle are too narrow to triangulate (depth and
    scale are ill-conditioned); excluded with the reason (degrees, default 2 = scale recovery's gate)."""
    max_triangulation_angle_deg: float = 60.0
    """Pairs meeting under a larger angle are excluded: the surfaces look too different for patch matching
    (degrees, default 60)."""
    ideal_angle_deg: float = 20.0
    """Angles up to this score fully; below it the score falls linearly to 0 at the minimum angle, above it
    linearly to 0.5 at the maximum (wider pairs are accurate but match less reliably; degrees, default 20)."""
    min_overlap: float = 0.2
    """Pairs where less than this share of the reference view's rays (at the scene depth) land inside the
    other image are excluded (default 0.2)."""


@dataclass(frozen=True)
class NeighbourSelection:
    """Output of :func:`select_neighbours`.

    neighbours: per view, the chosen neighbour indices, best first.
    angle_deg, overlap: N x N triangulation angle at the scene point (degrees) and overlap share (row = reference).
    excluded: [(i, j, reason)] unordered pairs (i < j) excluded in both directions.
    """

    neighbours: tuple
    angle_deg: np.ndarray
    overlap: np.ndarray
    excluded: tuple

    def pairs(self) -> list[tuple[int, int]]:
        """Unordered pairs (i < j) where one is a neighbour of the other."""
        return sorted({(min(i, j), max(i, j)) for i, nb in enumerate(self.neighbours) for j in nb})


def scene_point(T_world_cams: Sequence[np.ndarray]) -> np.ndarray:
    """Least-squares point nearest all optical axes (the object the views look at), world frame."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for T in T_world_cams:
        d = T[:3, 2] / np.linalg.norm(T[:3, 2])
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ T[:3, 3]
    if np.linalg.cond(A) > 1e8:  # all axes parallel: a point one metre ahead of the first view
        return T_world_cams[0][:3, 3] + T_world_cams[0][:3, 2]
    return np.linalg.solve(A, b)


def _overlap(T_wa, K_a, T_wb, K_b, hw, depth: float, n: int = 16) -> float:
    H, W = hw
    v, u = np.meshgrid(np.linspace(0, H - 1, n), np.linspace(0, W - 1, n), indexing="ij")
    rays = np.linalg.solve(K_a, np.stack([u.ravel(), v.ravel(), np.ones(n * n)]))  # z = 1
    X_w = T_wa[:3, :3] @ (rays * depth) + T_wa[:3, 3:4]
    T_bw = np.linalg.inv(T_wb)
    X_b = T_bw[:3, :3] @ X_w + T_bw[:3, 3:4]
    z = X_b[2]
    p = K_b @ X_b
    with np.errstate(divide="ignore", invalid="ignore"):
        ub, vb = p[0] / p[2], p[1] / p[2]
    return float(np.mean((z > 0) & (ub >= 0) & (ub <= W - 1) & (vb >= 0) & (vb <= H - 1)))


def select_neighbours(T_world_cams: Sequence[np.ndarray], Ks: Sequence[np.ndarray], hw: tuple[int, int],
                      names: Sequence[str] | None = None, config: NeighbourConfig = NeighbourConfig(),
                      depth_range_m: tuple[float, float] = (0.05, 10.0)) -> NeighbourSelection:
    """Neighbours of every view for multi-view stereo, by triangulation angle and overlap.

    The triangulation angle of (i, j) is the angle between the rays from both centres to the scene point
    seen by i: the point nearest all optical axes, moved onto i's optical axis (its depth clipped to
    ``depth_range_m``). Score = overlap * angle term (see ``NeighbourConfig``); a pair excluded for one
    direction is excluded for both, so that the pair list is symmetric.
    """
    T = [np.asarray(t, np.float64) for t in T_world_cams]
    n = len(T)
    if n < 2:
        raise InputError(f"neighbour selection: needs at least 2 views, got {n}")
    names = [str(k) for k in range(n)] if names is None else list(names)
    c = config
    X = scene_point(T)
    ang, ov = np.zeros((n, n)), np.zeros((n, n))
    for i in range(n):
        zi = T[i][:3, 2]
        depth = float(np.clip((X - T[i][:3, 3]) @ zi, *depth_range_m))
        P = T[i][:3, 3] + depth * zi
        for j in range(n):
            if i == j:
                continue
            ri, rj = T[i][:3, 3] - P, T[j][:3, 3] - P
            ang[i, j] = np.degrees(np.arccos(np.clip(ri @ rj / (np.linalg.norm(ri) * np.linalg.norm(rj)), -1, 1)))
            ov[i, j] = _overlap(T[i], Ks[i], T[j], Ks[j], hw, depth)
    excluded, bad = [], np.eye(n, dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            a, o = min(ang[i, j], ang[j, i]), min(ov[i, j], ov[j, i])
            reason = ""
            if a < c.min_triangulation_angle_deg:
                reason = (f"views '{names[i]}' and '{names[j]}' meet at {a:.2f} deg, under the "
                          f"{c.min_triangulation_angle_deg:g} deg triangulation gate: too narrow for depth and scale")
            elif max(ang[i, j], ang[j, i]) > c.max_triangulation_angle_deg:
                reason = (f"views '{names[i]}' and '{names[j]}' meet at {max(ang[i, j], ang[j, i]):.1f} deg, over "
                          f"{c.max_triangulation_angle_deg:g} deg: too wide for patch matching")
            elif o < c.min_overlap:
                reason = f"views '{names[i]}' and '{names[j]}' overlap by {o:.0%}, under {c.min_overlap:.0%}"
            if reason:
                excluded.append((i, j, reason))
                bad[i, j] = bad[j, i] = True
    lo, ideal, hi = c.min_triangulation_angle_deg, c.ideal_angle_deg, c.max_triangulation_angle_deg
    term = np.where(ang <= ideal, (ang - lo) / max(ideal - lo, 1e-9),
                    1.0 - 0.5 * (ang - ideal) / max(hi - ideal, 1e-9))
    score = np.where(bad, -np.inf, ov * np.clip(term, 0.0, 1.0))
    neighbours = []
    for i in range(n):
        order = [int(j) for j in np.argsort(-score[i], kind="stable") if np.isfinite(score[i, j])]
        neighbours.append(tuple(order[:c.max_neighbours]))
    return NeighbourSelection(tuple(neighbours), ang, ov, tuple(excluded))
