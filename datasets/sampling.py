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
