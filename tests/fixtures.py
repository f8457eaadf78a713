"""Tiny analytic fixtures: cameras looking down at a slanted plane (exact depth, exact matches)."""
from __future__ import annotations

import numpy as np

from mg_factor.geometry import look_at  # noqa: F401  (re-exported for the tests)

from mg_factor.types import Correspondences, PairPrediction, Scene, View, backproject, invert_rigid, \
    pixel_grid, project, transform

K_SMALL = np.array([[120.0, 0, 63.5], [0, 120.0, 35.5], [0, 0, 1]])


def plane_depth(T_world_cam, K, hw, n=(0.1, 0.05, 1.0), d=0.0):
    """Exact z-depth of the plane n.x = d seen by the camera."""
    H, W = hw
    n = np.asarray(n, float) / np.linalg.norm(n)
    rays_cam = backproject(pixel_grid(H, W), np.ones((H, W)), K)
    rays_w = rays_cam @ T_world_cam[:3, :3].T
    c = T_world_cam[:3, 3]
    t = (d - n @ c) / (rays_w @ n)
    return t.astype(np.float32)  # rays have z = 1 in camera, so t is the z-depth


def plane_scene(n_views=3, hw=(72, 128), radius=0.6, seed=0) -> Scene:
    rng = np.random.default_rng(seed)
    views = []
    for k in range(n_views):
        az = 2 * np.pi * k / n_views + rng.uniform(-0.2, 0.2)
        c = np.array([radius * 0.6 * np.cos(az), radius * 0.6 * np.sin(az), radius * 0.8])
        T = look_at(c, np.array([0.0, 0.0, 0.0]))
        depth = plane_depth(T, K_SMALL, hw)
        rgb = (rng.uniform(0, 255, (*hw, 3))).astype(np.uint8)
        views.append(View(f"v{k}", rgb, K_SMALL, T, depth=depth, depth_is_exact=True))
    return Scene("plane", tuple(views), "fixture")


def exact_matches(scene: Scene, i: int, j: int, stride: int = 4, conf: float = 10.0) -> Correspondences:
    vi, vj = scene.views[i], scene.views[j]
    H, W = vi.hw
    uv = pixel_grid(H, W)[::stride, ::stride].reshape(-1, 2)
    z = vi.depth[::stride, ::stride].reshape(-1)
    pw = transform(vi.T_world_cam, backproject(uv, z.astype(np.float64), vi.K))
    uvj, zj = project(transform(invert_rigid(vj.T_world_cam), pw), vj.K)
    ok = (zj > 0) & (uvj[:, 0] >= 0) & (uvj[:, 0] <= W - 1) & (uvj[:, 1] >= 0) & (uvj[:, 1] <= H - 1)
    return Correspondences(i, j, uv[ok], uvj[ok], np.full(ok.sum(), conf))


def scaled_prediction(scene: Scene, i: int, j: int, scale: float, conf_ii=None) -> PairPrediction:
    """Exact pointmaps of the pair multiplied by ``scale`` (MASt3R's unknown pair scale)."""
    vi, vj = scene.views[i], scene.views[j]
    H, W = vi.hw
    X_ii = backproject(pixel_grid(H, W), vi.depth.astype(np.float64), vi.K) * scale
    pw = transform(vj.T_world_cam, backproject(pixel_grid(H, W), vj.depth.astype(np.float64), vj.K))
    X_ij = transform(invert_rigid(vi.T_world_cam), pw) * scale
    C = np.full((H, W), 5.0) if conf_ii is None else conf_ii
    return PairPrediction(i, j, X_ii, X_ij, C, np.full((H, W), 5.0), np.full((H, W), 8.0), np.full((H, W), 8.0))


def reprojection_error(va: View, vb: View, T_world_a=None, T_world_b=None) -> np.ndarray:
    """Depth of view a moved into view b: |z_projected - z_b| at the landing pixels (metres).

    Checks pose direction on real captures: with correct T_world_cam the sensor depths agree to a few mm.
    """
    from mg_factor.types import depth_to_world

    Ta = va.T_world_cam if T_world_a is None else T_world_a
    Tb = vb.T_world_cam if T_world_b is None else T_world_b
    P = depth_to_world(va.depth, va.K, Ta)[va.depth > 0]
    uv, z = project(transform(invert_rigid(Tb), P), vb.K)
    H, W = vb.hw
    u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    zb = vb.depth[v[ok], u[ok]]
    return np.abs(z[ok][zb > 0] - zb[zb > 0])
