"""Numba kernels of hot per-point loops outside the grasping code, imported lazily by their callers (so that
light modules such as ``mg_factor.geometry`` do not load Numba on import). The gripper's box counts live in
``mg_factor.grasping.collision``."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def add_seen_through(points, M, m, near, tol_m, counts):
    """counts[i] += 1 where view (M, m) sees through point i: with (u z, v z, z) = M p - m, z > 1e-6, the
    rounded pixel (u, v) inside ``near`` (H x W window-minimum depth, inf = none) and near[v, u] > z + tol.

    ``seen_through``'s per-view test as one loop over the points: its NumPy passes over 2.4e5 points took
    about 10 ms per view (products, divisions, rounding, masks, a gather)."""
    H, W = near.shape
    for i in range(points.shape[0]):
        x, y, w = points[i, 0], points[i, 1], points[i, 2]
        z = M[2, 0] * x + M[2, 1] * y + M[2, 2] * w - m[2]
        if not z > 1e-6:
            continue
        u = np.rint((M[0, 0] * x + M[0, 1] * y + M[0, 2] * w - m[0]) / z)
        v = np.rint((M[1, 0] * x + M[1, 1] * y + M[1, 2] * w - m[1]) / z)
        if not (u >= 0 and u < W and v >= 0 and v < H):
            continue
        s = near[int(v), int(u)]
        if s != np.inf and s > z + tol_m:
            counts[i] += 1
