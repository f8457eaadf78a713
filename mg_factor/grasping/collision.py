"""Compiled point counts in the GraspNet gripper's boxes, for many grasps, approaches and depths at once.

The antipodal generator tests up to 12 approaches x 4 depths for each of ~200 contact pairs per scene against
~10^4 obstacle points. As NumPy array passes per pair this took ~0.5 s per scene (2.3-3 ms per pair, mostly
temporaries and fancy indexing); one Numba loop over the points does the same counts in ~0.4 ms per pair
(docs/grasps.md, "Speed"). The boxes are those of ``mg_factor.grasping.gripper`` (graspnetAPI's
``collision_detection``), with the same strict and non-strict inequalities.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def box_counts(points, c, y, X, Z, active, half_width, finger_width, depth_base, half_height, depths):
    """(n_collide, n_inner), both P x K x D int64: for grasp p, approach k and depth n, the number of
    ``points`` (M x 3) inside the fingers and the palm, and inside the closing region.

    Grasp p has its fingertip line through ``c[p]`` (t = c - depth x), closing axis ``y[p]``, approach
    ``X[p, k]`` and height axis ``Z[p, k]`` (orthonormal with y; P x K x 3), opening ``2 half_width[p]``
    and depth ``depths[n]``; approaches with ``active[p, k]`` False are skipped (counts 0). In gripper
    coordinates about c (x' = x - depth), per depth d: fingers -(d + db) < x' < 0 with w/2 < |y| < w/2 + fw,
    palm -(d + db + fw) < x' < -(d + db) with |y| < w/2 + fw, closing region -(d + db) < x' < 0 with
    |y| <= w/2, all with |z| < h/2."""
    P, K, D = X.shape[0], X.shape[1], depths.shape[0]
    n_col = np.zeros((P, K, D), np.int64)
    n_in = np.zeros((P, K, D), np.int64)
    x_min = -(depths.max() + depth_base + finger_width)
    for p in range(P):
        w2 = half_width[p]
        for i in range(points.shape[0]):
            d0, d1, d2 = points[i, 0] - c[p, 0], points[i, 1] - c[p, 1], points[i, 2] - c[p, 2]
            ya = abs(d0 * y[p, 0] + d1 * y[p, 1] + d2 * y[p, 2])
            if ya >= w2 + finger_width:
                continue
            inner = ya <= w2
            for k in range(K):
                if not active[p, k] or abs(d0 * Z[p, k, 0] + d1 * Z[p, k, 1] + d2 * Z[p, k, 2]) >= half_height:
                    continue
                x = d0 * X[p, k, 0] + d1 * X[p, k, 1] + d2 * X[p, k, 2]
                if x >= 0.0 or x <= x_min:
                    continue
                for n in range(D):
                    lo = -(depths[n] + depth_base)
                    if x > lo:
                        if inner:
                            n_in[p, k, n] += 1
                        else:
                            n_col[p, k, n] += 1
                    elif x < lo and x > lo - finger_width:
                        n_col[p, k, n] += 1
    return n_col, n_in

