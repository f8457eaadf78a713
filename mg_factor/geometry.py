"""Camera geometry shared by every module: pixel rays (K^-1), the look-at camera pose, the fundamental
matrix of two posed views, and the free-space test of points against posed depth maps (``seen_through``).

One place for each, so that the skew term of K and the OpenCV axis convention (x right, y down, z forward)
are written once. Depends on numpy (and OpenCV inside ``seen_through``); ``mg_factor.types`` builds on
it, not the other way round.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np


def column_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi): per-column min and max of an N x D array (N >= 1). NumPy's axis-0 reduction over a narrow
    C-ordered array is ~8x slower than one strided pass per column (18 vs 2 ms on 2.4e5 x 3)."""
    P = np.asarray(points)
    return (np.array([P[:, j].min() for j in range(P.shape[1])]),
            np.array([P[:, j].max() for j in range(P.shape[1])]))


def cell_keys(points: np.ndarray, cell_m: float) -> np.ndarray:
    """One int64 key per point (N x 3, N >= 1) for the grid cell of edge ``cell_m`` that contains it, in
    [0, number of keys) up to holes: row-major cell index, or for an absurd extent (far outliers) the rank
    of the cell among the occupied ones."""
    key = (points - column_bounds(points)[0]) / cell_m
    key = np.floor(key, out=key).astype(np.int64)
    dims = column_bounds(key)[1] + 1
    if float(np.prod(dims.astype(float))) < 2.0 ** 62:
        return (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    return np.unique(key, axis=0, return_inverse=True)[1].reshape(-1)


def in_box(points: np.ndarray, lo: np.ndarray, hi: np.ndarray, closed: bool = False) -> np.ndarray:
    """N bool: lo < p < hi in every coordinate (lo <= p <= hi with ``closed``); one column at a time, for
    the reason of ``column_bounds``."""
    P = np.asarray(points)
    out = np.ones(len(P), bool)
    for j in range(P.shape[1]):
        c = P[:, j]
        out &= (c >= lo[j]) & (c <= hi[j]) if closed else (c > lo[j]) & (c < hi[j])
    return out


def pixel_rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) -> camera rays (..., 3) with unit z: K^-1 (u, v, 1), skew included.

    A point at z-depth z on the ray of pixel uv is ``z * pixel_rays(uv, K)``.
    """
    uv = np.asarray(uv, dtype=np.float64)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def look_at(center, target, up=(0.0, 0.0, 1.0), roll_rad: float = 0.0) -> np.ndarray:
    """T_world_cam (4x4) of an OpenCV camera at ``center`` looking at ``target``, ``up`` upright in the image.

    ``roll_rad`` turns the camera about its optical axis afterwards. When looking straight along ``up``,
    the world y axis stands in for ``up``.
    """
    center = np.asarray(center, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    if roll_rad:
        c, s = np.cos(roll_rad), np.sin(roll_rad)
        x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = center
    return T


def fundamental_from_poses(K_a: np.ndarray, T_world_a: np.ndarray, K_b: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """F with x_b^T F x_a = 0 for pixels (OpenCV convention, homogeneous) of two posed views (T_world_cam)."""
    T_b_a = np.linalg.inv(T_world_b) @ T_world_a
    t = T_b_a[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(K_b).T @ tx @ T_b_a[:3, :3] @ np.linalg.inv(K_a)


def epipolar_distance(F: np.ndarray, x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """Distance of the pixels x_b (N x 2) to the epipolar lines F x_a of the pixels x_a (N x 2), pixels."""
    l = np.c_[x_a, np.ones(len(x_a))] @ F.T
    return np.abs(np.sum(l[:, :2] * x_b, 1) + l[:, 2]) / np.maximum(np.linalg.norm(l[:, :2], axis=1), 1e-12)


def seen_through(points: np.ndarray, depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray],
                 T_world_cams: Sequence[np.ndarray], tol_m: float = 0.005, window_px: int = 3) -> np.ndarray:
    """Per world point, the number of views that see through it: the point projects into the view and even
    the nearest depth within ``window_px`` x ``window_px`` pixels of its projection lies more than ``tol_m``
    beyond it. Such a point is in space that view observed as empty: a flying pixel, an edge bled onto the
    background, a heavy-tailed depth error in front of a surface.

    No evidence is no violation: outside the image, behind the camera, pixels without depth (0). A point's
    own view does not see through it (its own depth is in the window), and the window's minimum keeps
    silhouettes: a point on a foreground edge projects next to foreground pixels in the other view too."""
    import cv2

    from mg_factor.types import check_intrinsics   # here: types imports this module

    from mg_factor.kernels import add_seen_through

    P = np.ascontiguousarray(np.asarray(points, np.float64).reshape(-1, 3))
    n = np.zeros(len(P), np.int32)
    for d, K, T in zip(depths, Ks, T_world_cams):
        d = np.asarray(d, np.float32)
        near = np.where(d > 0, d, np.float32(np.inf))
        if window_px > 1:
            # OpenCV's erosion is the window minimum (replicated border), 20x faster than scipy's here
            near = cv2.erode(near, np.ones((window_px, window_px), np.uint8), borderType=cv2.BORDER_REPLICATE)
        K, T = check_intrinsics(K, "seen_through"), np.asarray(T, np.float64)
        M = K @ T[:3, :3].T                                   # world -> (u z, v z, z)
        add_seen_through(P, M, M @ T[:3, 3], np.ascontiguousarray(near), float(tol_m), n)
    return n
