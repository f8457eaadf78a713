"""Depth and multi-view consistency metrics against ground truth (or sensor reference) depth.

Evaluation pixels: a pixel counts when its estimated depth is > 0, its reference depth is > 0, and it is
inside the mask of a named pixel set (``PixelSets``). Every depth metric of report.json is given on:

* ``matched``: pixels holding a depth variable (the rounded correspondence pixels; with per-pixel
  refinement exactly the variables' pixels);
* ``fused``: the fusion mask V_i, the pixels unprojected into the cloud (paper eq. 14), with
  ``fused_propagated`` the part of it that holds no variable, whose depth comes from mask dilation and
  propagated corrections (``FuseConfig.match_dilate_px``, ``RefineConfig.propagate_px``);
* ``gt_covered``: the share of ground-truth pixels (reference depth inside the segmentation, plus the
  table) that V_i covers.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from mg_factor.types import Correspondences, DepthMaps, Scene, backproject, depth_to_world, transform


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


def depth_error_stats(scene: Scene, depth: DepthMaps, masks: Optional[Sequence[np.ndarray]] = None) -> dict:
    """{n_pixels, abs_rel, median_abs_mm, acc_1cm} over the evaluation pixels inside ``masks``.

    abs_rel = mean |Z - Z_ref| / Z_ref; median_abs_mm = median |Z - Z_ref| in mm; acc_1cm = share of
    pixels with |Z - Z_ref| < 1 cm (NaN without pixels).
    """
    est, ref = depth_errors(scene, depth, masks)
    out = {"n_pixels": int(len(est))}
    if len(est):
        err = np.abs(est - ref)
        out.update(abs_rel=float(np.mean(err / ref)), median_abs_mm=float(np.median(err) * 1000),
                   acc_1cm=float(np.mean(err < 0.01)))
    else:
        out.update(abs_rel=float("nan"), median_abs_mm=float("nan"), acc_1cm=float("nan"))
    return out


def depth_metrics(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences],
                  masks: Optional[Sequence[np.ndarray]] = None) -> dict:
    """``depth_error_stats`` on ``masks`` plus consistency_mm (median distance between matched 3D points)."""
    return {"consistency_mm": consistency_mm(scene, depth, matches), **depth_error_stats(scene, depth, masks)}


# --------------------------------------------------------------------------- named pixel sets
TABLE_BAND_M = 0.02
"""Table pixels of labelled scenes: label 0 with the reference point within this of the world plane z = 0, m."""

COVERED_TOL_M = 0.005
"""``gt_covered.share_within_5mm``: a covered pixel also counts as accurate when |Z - Z_ref| is below this."""

PIXEL_SET_DOC = {
    "matched": "pixels holding a depth variable (rounded correspondence pixels; the refinement's variables)",
    "fused": "V_i: the pixels unprojected into the cloud (before the radius filter and voxel merging)",
    "fused_propagated": "V_i pixels holding no variable: depth from mask dilation / propagated corrections",
    "gt_covered": "ground-truth pixels (reference depth in the segmentation, plus the table of labelled "
                  f"scenes: label 0 within {TABLE_BAND_M * 100:g} cm of z = 0) that V_i covers",
}
"""What each set of ``pixel_set_metrics`` means (copied into report.json as ``pixel_sets``)."""


@dataclass(frozen=True)
class PixelSets:
    """Per-view H x W bool masks of the named pixel sets (see module docstring).

    Attributes:
        matched: pixels holding a depth variable.
        fused: V_i, the pixels that enter the cloud.
        propagated: ``fused & ~matched``, fused pixels whose depth did not come from a variable.
        reference: ground-truth pixels of the segmented objects and the table (None without reference depth).
        segmented: the segmentation S_i (the part of ``reference`` the fusion is asked to cover).
        corrected: the pixels that received a propagated refinement correction (None without refinement).
    """

    matched: tuple
    fused: tuple
    propagated: tuple
    reference: Optional[tuple]
    segmented: tuple
    corrected: Optional[tuple] = None


def table_pixels(scene: Scene, band_m: float = TABLE_BAND_M) -> Optional[list[np.ndarray]]:
    """Table pixels of labelled scenes whose world frame is the table (synthetic scenes, GraspNet): label 0
    with the *reference* point within ``band_m`` of z = 0. None when a view lacks labels or reference depth."""
    if any(v.instance_ids is None or v.depth is None for v in scene.views):
        return None
    out = []
    for v in scene.views:
        z = depth_to_world(v.depth, v.K, v.T_world_cam)[..., 2]
        out.append((v.instance_ids == 0) & (v.depth > 0) & (np.abs(z) < band_m))
    return out


def pixel_sets(scene: Scene, matched: Sequence[np.ndarray], fused: Sequence[np.ndarray],
               segmented: Sequence[np.ndarray], corrected: Optional[Sequence[np.ndarray]] = None,
               table_band_m: float = TABLE_BAND_M) -> PixelSets:
    """The named sets from masks the pipeline has: matched (variables), fused (V_i), the segmentation S_i and
    optionally the propagation mask; ``reference`` = (reference depth > 0) & (S_i | table)."""
    matched = tuple(np.asarray(m, bool) for m in matched)
    fused = tuple(np.asarray(m, bool) for m in fused)
    segmented = tuple(np.asarray(m, bool) for m in segmented)
    reference = None
    if all(v.depth is not None for v in scene.views):
        table = table_pixels(scene, table_band_m)
        reference = tuple((v.depth > 0) & (segmented[k] | (table[k] if table is not None else False))
                          for k, v in enumerate(scene.views))
    return PixelSets(matched, fused, tuple(f & ~m for f, m in zip(fused, matched)), reference, segmented,
                     None if corrected is None else tuple(np.asarray(c, bool) for c in corrected))


def gt_coverage(scene: Scene, depth: DepthMaps, sets: PixelSets) -> Optional[dict]:
    """``gt_covered``: share of the reference pixels that V_i covers (with an estimate > 0), also split into
    the segmented part and the table, and the share covered with |Z - Z_ref| < 5 mm. None without reference."""
    if sets.reference is None:
        return None
    table = table_pixels(scene)
    n_ref = n_cov = n_acc = 0
    n_seg = n_seg_cov = n_tab = n_tab_cov = 0
    for k, v in enumerate(scene.views):
        ref = sets.reference[k]
        cov = ref & sets.fused[k] & (depth.depth[k] > 0)
        acc = cov & (np.abs(depth.depth[k].astype(np.float64) - v.depth) < COVERED_TOL_M)
        seg = ref & sets.segmented[k]
        n_ref, n_cov, n_acc = n_ref + int(ref.sum()), n_cov + int(cov.sum()), n_acc + int(acc.sum())
        n_seg, n_seg_cov = n_seg + int(seg.sum()), n_seg_cov + int((cov & seg).sum())
        if table is not None:
            tab = ref & table[k] & ~sets.segmented[k]
            n_tab, n_tab_cov = n_tab + int(tab.sum()), n_tab_cov + int((cov & tab).sum())

    def share(a, b):
        return a / b if b else float("nan")

    out = {"share": share(n_cov, n_ref), "share_within_5mm": share(n_acc, n_ref), "n_gt_pixels": n_ref,
           "n_pixels": n_cov, "segmented_share": share(n_seg_cov, n_seg), "n_segmented_gt_pixels": n_seg}
    if table is not None:
        out.update(table_share=share(n_tab_cov, n_tab), n_table_gt_pixels=n_tab)
    return out


def pixel_set_metrics(scene: Scene, depth: DepthMaps, sets: PixelSets) -> Optional[dict]:
    """Depth error statistics of ``depth`` on every named set; None without reference depth.

    Returns {matched, fused (+ share_propagated), fused_propagated (+ n_corrected), gt_covered}.
    """
    if all(v.depth is None for v in scene.views):
        return None
    fused = depth_error_stats(scene, depth, sets.fused)
    prop = depth_error_stats(scene, depth, sets.propagated)
    fused["share_propagated"] = prop["n_pixels"] / fused["n_pixels"] if fused["n_pixels"] else float("nan")
    if sets.corrected is not None:
        prop["n_corrected"] = int(sum(int((p & c).sum()) for p, c in zip(sets.propagated, sets.corrected)))
    return {"matched": depth_error_stats(scene, depth, sets.matched), "fused": fused, "fused_propagated": prop,
            "gt_covered": gt_coverage(scene, depth, sets)}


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


def sensor_noise_calibration(scene: Scene, depth: DepthMaps, sigma_z: Sequence[np.ndarray],
                             matches: Sequence[Correspondences], masks: Sequence[np.ndarray]) -> Optional[dict]:
    """Calibration of sigma against *sensor* depth with the sensor's own noise accounted for (issue 11, item 6).

    The sensor's noise is measured from its cross-view disagreement: for every correspondence (x_i, x_j), the
    sensor point of x_i is moved into view j and its z compared with view j's sensor depth at x_j; with
    independent, depth-proportional noise the relative difference has variance 2 sigma_rel^2, so
    sigma_sensor_rel = 1.4826 MAD(dz / z) / sqrt(2) (robust to wrong matches). On the pixels ``masks``:
    ``coverage_2sigma`` counts |z - z_sensor| <= 2 sigma (the estimate's sigma alone) and
    ``coverage_2sigma_with_sensor`` |z - z_sensor| <= 2 sqrt(sigma^2 + (sigma_sensor_rel z)^2), the
    figure that is comparable to the synthetic coverage. None without sensor depth.
    """
    if any(v.depth is None for v in scene.views):
        return None
    rel = []
    for m in matches:
        vi, vj = scene.views[m.i], scene.views[m.j]
        zi, zj = _nearest(vi.depth, m.uv_i), _nearest(vj.depth, m.uv_j)
        ok = (zi > 0) & (zj > 0)
        if not ok.any():
            continue
        Xw = transform(vi.T_world_cam, backproject(m.uv_i[ok], zi[ok].astype(np.float64), vi.K))
        zc = transform(np.linalg.inv(vj.T_world_cam), Xw)[:, 2]
        rel.append((zc - zj[ok]) / zj[ok])
    if not rel:
        return None
    r = np.concatenate(rel)
    sig_s = float(1.4826 * np.median(np.abs(r - np.median(r))) / np.sqrt(2))
    e, s, z = [], [], []
    for v, d, sg, mk in zip(scene.views, depth.depth, sigma_z, masks):
        ok = np.asarray(mk, bool) & (v.depth > 0) & (d > 0) & (np.asarray(sg) > 0)
        e.append(np.abs(d - v.depth)[ok]); s.append(np.asarray(sg)[ok]); z.append(v.depth[ok])
    e, s, z = map(np.concatenate, (e, s, z))
    if not len(e):
        return None
    from scipy.stats import spearmanr
    tot = np.sqrt(s ** 2 + (sig_s * z) ** 2)
    return {"sigma_sensor_rel": sig_s, "sigma_sensor_mm_at_median_depth": float(sig_s * np.median(z) * 1e3),
            "n_sensor_pairs": int(len(r)), "n_pixels": int(len(e)),
            "coverage_2sigma": float(np.mean(e <= 2 * s)), "coverage_2sigma_with_sensor": float(np.mean(e <= 2 * tot)),
            "spearman_with_sensor": float(spearmanr(tot, e).correlation) if len(e) > 2 else float("nan")}
