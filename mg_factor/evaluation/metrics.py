"""Depth and multi-view consistency metrics against ground truth (or sensor reference) depth.

Evaluation pixels: a pixel counts when its estimated depth is > 0, its reference depth is > 0, and it is
inside ``masks`` when given. The pipeline passes the valid-match masks (pixels with a tau_Q-filtered
correspondence in another view), i.e. exactly the pixels that are unprojected into the fused cloud
(paper eq. 13), so the numbers describe the geometry the grasp detector receives.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from mg_factor.types import Correspondences, DepthMaps, Scene, backproject, transform


def match_masks(matches: Sequence[Correspondences], n_views: int, hw: tuple[int, int]) -> list[np.ndarray]:
    """Per view, the pixels (rounded) that take part in at least one correspondence."""
    H, W = hw
    masks = [np.zeros((H, W), bool) for _ in range(n_views)]
    for m in matches:
        for view, uv in ((m.i, m.uv_i), (m.j, m.uv_j)):
            u = np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1)
            v = np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1)
            masks[view][v, u] = True
    return masks


def _nearest(img, uv):
    H, W = img.shape[:2]
    return img[np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1), np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1)]


def consistency_mm(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences],
                   T_world_cam: Optional[Sequence[np.ndarray]] = None) -> float:
    """Median world-frame distance (mm) between the two back-projected points of each correspondence."""
    poses = T_world_cam if T_world_cam is not None else [v.T_world_cam for v in scene.views]
    d = []
    for m in matches:
        vi, vj = scene.views[m.i], scene.views[m.j]
        zi, zj = _nearest(depth.depth[m.i], m.uv_i), _nearest(depth.depth[m.j], m.uv_j)
        ok = (zi > 0) & (zj > 0)
        pi = transform(poses[m.i], backproject(m.uv_i[ok], zi[ok].astype(np.float64), vi.K))
        pj = transform(poses[m.j], backproject(m.uv_j[ok], zj[ok].astype(np.float64), vj.K))
        d.append(np.linalg.norm(pi - pj, axis=1))
    d = np.concatenate(d) if d else np.zeros(0)
    return float(np.median(d) * 1000) if len(d) else float("nan")


def depth_errors(scene: Scene, depth: DepthMaps, masks: Optional[Sequence[np.ndarray]] = None):
    """Concatenated (estimate, reference) depths over the evaluation pixels of all views."""
    est, ref = [], []
    for k, v in enumerate(scene.views):
        if v.depth is None:
            continue
        ok = (depth.depth[k] > 0) & (v.depth > 0)
        if masks is not None:
            ok &= masks[k]
        est.append(depth.depth[k][ok].astype(np.float64))
        ref.append(v.depth[ok].astype(np.float64))
    if not est:
        return np.zeros(0), np.zeros(0)
    return np.concatenate(est), np.concatenate(ref)


def depth_metrics(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences],
                  masks: Optional[Sequence[np.ndarray]] = None) -> dict:
    """{abs_rel, median_abs_mm, acc_1cm, consistency_mm, n_pixels} (paper-style depth metrics).

    abs_rel = mean |Z - Z_ref| / Z_ref; median_abs_mm = median |Z - Z_ref| in mm; acc_1cm = share of
    pixels with |Z - Z_ref| < 1 cm; consistency_mm = median distance between matched 3D points.
    """
    est, ref = depth_errors(scene, depth, masks)
    out = {"consistency_mm": consistency_mm(scene, depth, matches), "n_pixels": int(len(est))}
    if len(est):
        err = np.abs(est - ref)
        out.update(abs_rel=float(np.mean(err / ref)), median_abs_mm=float(np.median(err) * 1000),
                   acc_1cm=float(np.mean(err < 0.01)))
    else:
        out.update(abs_rel=float("nan"), median_abs_mm=float("nan"), acc_1cm=float("nan"))
    return out


def true_scales(scene: Scene, zhat: DepthMaps) -> Optional[list[float]]:
    """Per-view scale mapping Z_hat to the exact depth: exp(median log(Z_gt / Z_hat)) over valid pixels.

    The simulator's smooth distortion is zero-mean in log depth per view, so this is the scale that
    removes only the global factor. None when a view has no exact depth.
    """
    out = []
    for k, v in enumerate(scene.views):
        if v.depth is None or not v.depth_is_exact:
            return None
        ok = (v.depth > 0) & (zhat.depth[k] > 0)
        out.append(float(np.exp(np.median(np.log(v.depth[ok] / zhat.depth[k][ok])))))
    return out



def table_plane_residual(scene: Scene, depth: DepthMaps, masks: Sequence[np.ndarray], select_band_m: float = 0.03,
                         T_world_cam: Optional[Sequence[np.ndarray]] = None) -> Optional[dict]:
    """Distance to the world plane z = 0 of the points of ``depth`` on table pixels, for captures whose world
    frame is the table (GraspNet: z up, table top at z = 0, exact partial ground truth).

    Table pixels: inside ``masks``, label 0 (``instance_ids == 0``, "not an object") and, because label 0 also
    covers the robot rig and the floor beyond the table, with the *sensor* depth's point within
    ``select_band_m`` of the plane (selected by the reference, so the estimate's own errors do not decide
    which pixels count). Returns None when a view lacks labels or sensor depth; else n_points,
    median_abs_mm, median_z_mm (signed, + = above the table), rms_mm, and sensor_median_abs_mm (the
    sensor depth's own residual on the same pixels).
    """
    if any(v.instance_ids is None or v.depth is None for v in scene.views):
        return None
    poses = T_world_cam if T_world_cam is not None else [v.T_world_cam for v in scene.views]
    z, zs = [], []
    for k, v in enumerate(scene.views):
        ok = masks[k] & (v.instance_ids == 0) & (depth.depth[k] > 0) & (v.depth > 0)
        vv, uu = np.nonzero(ok)
        uv = np.stack([uu, vv], -1).astype(np.float64)
        z_sensor = transform(v.T_world_cam, backproject(uv, v.depth[ok].astype(np.float64), v.K))[:, 2]
        on_table = np.abs(z_sensor) < select_band_m
        z.append(transform(poses[k], backproject(uv[on_table], depth.depth[k][ok][on_table].astype(np.float64),
                                                 v.K))[:, 2])
        zs.append(z_sensor[on_table])
    z, zs = np.concatenate(z), np.concatenate(zs)
    if not len(z):
        return {"n_points": 0}
    return {"n_points": int(len(z)), "median_abs_mm": float(np.median(np.abs(z)) * 1e3),
            "median_z_mm": float(np.median(z) * 1e3), "rms_mm": float(np.sqrt(np.mean(z ** 2)) * 1e3),
            "sensor_median_abs_mm": float(np.median(np.abs(zs)) * 1e3), "select_band_mm": select_band_m * 1e3}
