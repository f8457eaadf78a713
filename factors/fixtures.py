"""Tiny exact-geometry fixtures for tests and benchmarks of the refinement (no renderer needed).

:func:`make_plane_scene`: a table plane (z = 0) with a raised square "box top", seen by ``n_views`` cameras on
an arc, analytic ray casting, exact depth. :func:`perturb_depth` adds the two error kinds the simulator has
(smooth log-depth distortion per view, per-pixel noise); :func:`exact_correspondences` matches pixels by
exact reprojection with a visibility test, sub-pixel noise and a share of outliers.
"""
from __future__ import annotations

import numpy as np

from mg_factor.geometry import look_at
from mg_factor.types import Correspondences, Scene, View, backproject, pixel_grid, project, transform


def _raycast(K, T_world_cam, H, W, box_half=0.06, box_h=0.05):
    d_cam = backproject(pixel_grid(H, W), np.ones((H, W)), K)      # unit-z rays
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    d_w = d_cam @ R.T
    depth = np.zeros((H, W))
    inst = np.zeros((H, W), np.int32)
    for h, label, bounded in ((0.0, 0, False), (box_h, 1, True)):
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (h - c[2]) / d_w[..., 2]                               # z-depth along the unit-z ray
        p = c + s[..., None] * d_w
        ok = s > 0
        if bounded:
            ok &= (np.abs(p[..., 0]) <= box_half) & (np.abs(p[..., 1]) <= box_half)
        closer = ok & ((depth == 0) | (s < depth))
        depth[closer] = s[closer]
        inst[closer] = label
    return depth, inst


def make_plane_scene(n_views: int = 3, H: int = 72, W: int = 96, radius: float = 0.5, height: float = 0.35,
                     arc_deg: float = 60.0, seed: int = 0) -> Scene:
    """Exact scene: table + box top, ``n_views`` cameras on an arc of ``arc_deg`` degrees."""
    rng = np.random.default_rng(seed)
    f = 1.6 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    views = []
    for k, a in enumerate(np.deg2rad(np.linspace(-arc_deg / 2, arc_deg / 2, n_views))):
        c = np.array([radius * np.sin(a), -radius * np.cos(a), height])
        T = look_at(c, np.array([0.0, 0.0, 0.02]))
        depth, inst = _raycast(K, T, H, W)
        rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        views.append(View(f"{k:02d}", rgb, K, T, depth.astype(np.float32), inst, depth_is_exact=True))
    return Scene("planes", tuple(views), source=f"fixtures.make_plane_scene(seed={seed})")


def perturb_depth(scene: Scene, smooth_rel: float = 0.02, pixel_rel: float = 0.0, seed: int = 0):
    """Per view: exact depth x exp(smooth low-frequency field + per-pixel noise) (both relative, 1 sigma)."""
    rng = np.random.default_rng(seed)
    out = []
    for v in scene.views:
        H, W = v.hw
        yy, xx = np.mgrid[0:H, 0:W] / max(H, W)
        a = rng.standard_normal(4)
        field = smooth_rel * (a[0] + a[1] * np.sin(2.5 * xx + a[2]) + a[3] * np.cos(2.0 * yy)) / 1.5
        field += pixel_rel * rng.standard_normal((H, W))
        out.append((v.depth * np.exp(field)).astype(np.float32))
    return out


def exact_correspondences(scene: Scene, stride: int = 2, noise_px: float = 0.3, outlier_share: float = 0.0,
                          q_range=(4.0, 10.0), seed: int = 0, both_orders: bool = False) -> list[Correspondences]:
    """Pixels of view i (every ``stride``-th) matched to their exact reprojection in j, plus noise/outliers."""
    rng = np.random.default_rng(seed)
    n = len(scene)
    H, W = scene.hw
    out = []
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j and (both_orders or i < j)]
    for i, j in pairs:
        vi, vj = scene.views[i], scene.views[j]
        uv = pixel_grid(H, W)[::stride, ::stride].reshape(-1, 2)
        z = vi.depth[::stride, ::stride].reshape(-1).astype(np.float64)
        ok = z > 0
        uv, z = uv[ok], z[ok]
        pw = transform(vi.T_world_cam, backproject(uv, z, vi.K))
        uvj, zj = project(transform(vj.T_cam_world, pw), vj.K)
        inside = (zj > 0) & (uvj[:, 0] > -0.5) & (uvj[:, 0] < W - 0.5) & (uvj[:, 1] > -0.5) & (uvj[:, 1] < H - 0.5)
        uv, uvj, zj = uv[inside], uvj[inside], zj[inside]
        ju, jv = np.rint(uvj[:, 0]).astype(int), np.rint(uvj[:, 1]).astype(int)
        vis = np.abs(vj.depth[jv, ju] - zj) < 0.01 * zj + 0.003
        uv, uvj = uv[vis], uvj[vis]
        uvj = uvj + noise_px * rng.standard_normal(uvj.shape)
        n_out = int(round(outlier_share * len(uv)))
        if n_out:
            idx = rng.choice(len(uv), n_out, replace=False)
            uvj[idx] += rng.uniform(-15, 15, (n_out, 2))
        uvj[:, 0] = np.clip(uvj[:, 0], 0, W - 1)
        uvj[:, 1] = np.clip(uvj[:, 1], 0, H - 1)
        q = rng.uniform(*q_range, len(uv))
        out.append(Correspondences(i, j, uv, uvj, q))
    return out
