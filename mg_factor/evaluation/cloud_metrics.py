"""Point-cloud accuracy against a reference cloud: Chamfer distance, F-score, accuracy, completeness.

Definitions (P = estimate, G = reference, d(x, Y) = distance from x to its nearest neighbour in Y):

* ``accuracy_mm``     = mean_{p in P} d(p, G)                  (how far estimated points are from the truth)
* ``completeness_mm`` = mean_{g in G} d(g, P)                  (how far true surface is from the estimate)
* ``chamfer_mm``      = (accuracy_mm + completeness_mm) / 2    (symmetric mean; the DTU / Tanks&Temples form)
* ``precision_5mm``   = share of P with d(p, G) < 5 mm;  ``completeness_5mm`` (recall) = share of G with d(g, P) < 5 mm
* ``fscore_5mm``      = harmonic mean of the two.

Nearest neighbours use scipy's cKDTree (exact, multi-threaded).
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from scipy.spatial import cKDTree

from mg_factor.errors import InputError


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(getattr(a, "points", a), dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"cloud metrics: '{name}' has shape {a.shape}, expected N x 3")
    if not np.all(np.isfinite(a)):
        raise InputError(f"cloud metrics: '{name}' contains non-finite points")
    return a


def nn_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Distance from each point of ``src`` to its nearest neighbour in ``dst`` (metres)."""
    if len(dst) == 0:
        return np.full(len(src), np.inf)
    return cKDTree(dst).query(src, k=1, workers=-1)[0]


def cloud_metrics(pred, gt, threshold_m: float = 0.005) -> dict:
    """Metrics of ``pred`` (N x 3 or anything with ``.points``) against ``gt`` (M x 3), see the module doc.

    Returns {chamfer_mm, fscore_5mm, accuracy_mm, completeness_mm, precision_5mm, completeness_5mm,
    n_points, n_gt}; the ``5mm`` keys use ``threshold_m`` (default 0.005). An empty estimate gives
    inf distances and zero scores rather than an exception, so a failed fusion still reports.
    """
    P, G = _points(pred, "pred"), _points(gt, "gt")
    if len(G) == 0:
        raise InputError("cloud metrics: the reference cloud is empty")
    out = {"n_points": int(len(P)), "n_gt": int(len(G))}
    if len(P) == 0:
        return {**out, "chamfer_mm": float("inf"), "fscore_5mm": 0.0, "accuracy_mm": float("inf"),
                "completeness_mm": float("inf"), "precision_5mm": 0.0, "completeness_5mm": 0.0}
    d_pg, d_gp = nn_distances(P, G), nn_distances(G, P)
    prec, rec = float(np.mean(d_pg < threshold_m)), float(np.mean(d_gp < threshold_m))
    f = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
    acc, comp = float(d_pg.mean() * 1000), float(d_gp.mean() * 1000)
    return {**out, "chamfer_mm": (acc + comp) / 2, "fscore_5mm": f, "accuracy_mm": acc, "completeness_mm": comp,
            "precision_5mm": prec, "completeness_5mm": rec}


def evaluate_fused(cloud, scene, config=None, seg: Optional[Sequence[np.ndarray]] = None,
                   threshold_m: float = 0.005) -> Optional[dict]:
    """Metrics of a fused cloud against ``gt_cloud`` of the same views and segmentation (None without GT depth).

    One call in the pipeline: ``report["metrics"]["fused"] = evaluate_fused(cloud, scene, cfg.fuse)``.
    """
    from mg_factor.fuse import FuseConfig, gt_cloud

    if any(v.depth is None for v in scene.views):
        return None
    return cloud_metrics(cloud, gt_cloud(scene, config or FuseConfig(), seg), threshold_m)


def point_errors_along_ray(cloud, scene) -> np.ndarray:
    """True error of each fused point along the ray of its source view, metres (NaN where unknown).

    The point p (source camera frame) projects to a pixel whose reference depth z_ref gives the true
    surface point on the same ray, p * z_ref / z; the error is |p| * |1 - z_ref / z|. This is the quantity
    the per-point ``sigma`` describes. Pixels without reference depth give NaN.
    """
    from mg_factor.types import invert_rigid, project, transform

    err = np.full(len(cloud), np.nan)
    for k, v in enumerate(scene.views):
        sel = np.flatnonzero(cloud.view == k)
        if v.depth is None or len(sel) == 0:
            continue
        p = transform(invert_rigid(v.T_world_cam), cloud.points[sel])
        uv, z = project(p, v.K)
        H, W = v.hw
        u, r = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        ok = (z > 0) & (u >= 0) & (u < W) & (r >= 0) & (r < H)
        z_ref = np.zeros(len(sel))
        z_ref[ok] = v.depth[r[ok], u[ok]]
        ok &= z_ref > 0
        err[sel[ok]] = np.linalg.norm(p[ok], axis=1) * np.abs(1 - z_ref[ok] / z[ok])
    return err


def sigma_calibration(cloud, scene, k: float = 2.0) -> Optional[dict]:
    """How well the per-point sigma predicts the true error (points with sigma > 0 and a reference).

    Returns {coverage_2sigma (share with error <= k sigma; ~0.954 for calibrated Gaussian errors at k = 2),
    spearman (rank correlation of sigma and error), median_z (median error / sigma), n}; None when no
    point has both.
    """
    from scipy.stats import spearmanr

    if any(v.depth is None for v in scene.views):
        return None
    e = point_errors_along_ray(cloud, scene)
    ok = np.isfinite(e) & (cloud.sigma > 0)
    if ok.sum() < 3:
        return None
    e, s = e[ok], cloud.sigma[ok]
    rho = spearmanr(s, e).statistic if np.ptp(s) > 0 else float("nan")
    return {"coverage_2sigma": float(np.mean(e <= k * s)), "spearman": float(rho),
            "median_z": float(np.median(e / s)), "n": int(ok.sum())}
