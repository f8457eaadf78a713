"""From a fused cloud and its views to generator inputs: the grasp surface (fused cloud plus dense object
pixels, less what another view sees through), depth obstacles, object id per point, camera centres, table plane.

The fused cloud keeps, per point, the view and pixel of its representative observation; the object id is
that pixel's instance label (``View.instance_ids``, saved as ``instance_ids`` in ``depth/<view>.npz``).
The support plane is fitted (Open3D RANSAC) to the background pixels of the views' depth maps.
"""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import open3d as o3d

from mg_factor.errors import InputError
from mg_factor.fuse import FusedCloud
from mg_factor.geometry import column_bounds, in_box, pixel_rays, seen_through
from mg_factor.grasping.antipodal import AntipodalConfig, GraspSet, generate_grasps


def cloud_object_ids(view: np.ndarray, pixel: np.ndarray, instance_maps: Sequence[Optional[np.ndarray]]) -> Optional[np.ndarray]:
    """Object id per cloud point from its (view, pixel) and the views' H x W instance maps; None when any
    view lacks a map."""
    if len(instance_maps) == 0 or any(m is None for m in instance_maps):
        return None
    view = np.asarray(view, np.int64)
    pixel = np.asarray(pixel, np.int64)
    if len(view) and (view.min() < 0 or view.max() >= len(instance_maps)):
        raise InputError(f"cloud_object_ids: view index {int(view.max())} beyond {len(instance_maps)} instance maps")
    ids = np.zeros(len(view), np.int64)
    # one pass over the points sorted by view (a boolean mask per view costs 5x more on 10^5 points)
    order = np.argsort(view, kind="stable")
    bounds = np.searchsorted(view[order], np.arange(len(instance_maps) + 1))
    for k, m in enumerate(instance_maps):
        sel = order[bounds[k]:bounds[k + 1]]
        if len(sel):
            m = np.asarray(m)
            u, v = pixel[sel, 0], pixel[sel, 1]
            if u.max() >= m.shape[1] or v.max() >= m.shape[0] or u.min() < 0 or v.min() < 0:
                raise InputError(f"cloud_object_ids: pixels of view {k} fall outside its {m.shape} instance map")
            ids[sel] = m[v, u]
    return ids


def fit_support_plane(points: np.ndarray, objects: Optional[np.ndarray] = None, distance_m: float = 0.005,
                      seed: int = 0, min_share: float = 0.3, min_share_standing: float = 0.1) -> Optional[np.ndarray]:
    """Dominant plane (n, d) of background points, n oriented towards ``objects`` (their median side).

    Accepted when it holds ``min_share`` of the background points within ``distance_m``, or, with object
    points given, at least ``min_share_standing`` of them while the objects stand on it: at most 5 % of
    the object points lie more than 1 cm below it and their 5th percentile height is within 1 cm of it.
    The second test is for stereo depth of a textureless table, whose noise leaves few inliers at 5 mm
    (measured on the GraspNet sample: 16 %, with the objects' 5th percentile at 0 mm). None when fewer than
    100 points or neither test passes."""
    P = np.asarray(points, float)
    P = P[np.all(np.isfinite(P), axis=1)]
    if len(P) < 100:
        return None
    if objects is not None and len(objects):
        # the table is what the objects stand on: keep background within 0.5 m of them
        c = np.median(objects, axis=0)
        P = P[np.linalg.norm(P - c, axis=1) < 0.5]
        if len(P) < 100:
            return None
    if len(P) > 50000:
        P = P[np.random.default_rng(seed).choice(len(P), 50000, replace=False)]
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    o3d.utility.random.seed(seed)
    plane, inl = pcd.segment_plane(distance_m, 3, 200)
    plane = np.asarray(plane, float)
    plane /= np.linalg.norm(plane[:3])
    have_objects = objects is not None and len(objects) > 0
    if have_objects and np.median(objects @ plane[:3] + plane[3]) < 0:
        plane = -plane
    share = len(inl) / len(P)
    if share >= min_share:
        return plane
    if have_objects and share >= min_share_standing:
        h = objects @ plane[:3] + plane[3]
        if np.mean(h < -0.01) <= 0.05 and abs(np.quantile(h, 0.05)) <= 0.01:
            return plane
    return None


def background_points(depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray], T_world_cams: Sequence[np.ndarray],
                      masks: Sequence[np.ndarray], stride: int = 4) -> np.ndarray:
    """World points of the masked pixels (every ``stride``-th row and column) of the depth maps."""
    out = []
    for d, K, T, m in zip(depths, Ks, T_world_cams, masks):
        d = np.asarray(d, float)[::stride, ::stride]
        m = np.asarray(m, bool)[::stride, ::stride] & (d > 0) & np.isfinite(d)
        v, u = np.nonzero(m)
        z = d[v, u]
        uu, vv = u * stride, v * stride
        pc = pixel_rays(np.stack([uu, vv], 1), K) * z[:, None]
        out.append(pc @ T[:3, :3].T + T[:3, 3])
    return np.concatenate(out) if out else np.zeros((0, 3))


def dense_surface(depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray], T_world_cams: Sequence[np.ndarray],
                  instance_maps: Sequence[Optional[np.ndarray]], cloud_points: np.ndarray,
                  sigmas: Optional[Sequence[np.ndarray]] = None, confs: Optional[Sequence[np.ndarray]] = None,
                  min_conf: float = 3.0, support_plane: Optional[np.ndarray] = None, margin_m: float = 0.1,
                  view_names: Sequence[str] = (), stride: int = 1) -> FusedCloud:
    """Every object pixel of the dense depth maps as a cloud (view, pixel and sigma kept), for grasping.

    Object pixels: instance > 0 when every view is labelled, else pixels within ``margin_m`` of the fused
    cloud's bounding box and more than 5 mm above the support plane (all of them without a plane). Where
    sigma / confidence maps are given, a pixel also needs sigma > 0 (an estimate exists) and C_hat >
    ``min_conf`` (the fusion's tau_C). Only every ``stride``-th row and column is taken.

    Why: the fused cloud keeps only matched pixels (paper eq. 13), so a face that one view alone sees is
    missing, and with it the opposite contact of every grasp across the object. The dense depth has that
    face, with its sigma (measured in docs/grasps.md over eight families: AB's AP 71.7 -> 79.8, AB / ground
    truth 0.72 -> 0.82).
    """
    if len(cloud_points) == 0 or len(depths) == 0:
        return FusedCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros((0, 2)),
                          tuple(view_names))
    have = len(instance_maps) == len(depths) and all(m is not None for m in instance_maps)
    lo, hi = column_bounds(cloud_points)
    lo, hi = lo - margin_m, hi + margin_m
    pts, sig, view, pix = [], [], [], []
    for k, (d, K, T) in enumerate(zip(depths, Ks, T_world_cams)):
        d = np.asarray(d, float)
        for what, maps in (("instance map", instance_maps if have else None), ("sigma map", sigmas),
                           ("confidence map", confs)):
            if maps is not None and np.shape(maps[k]) != d.shape:
                name = view_names[k] if k < len(view_names) else k
                raise InputError(f"dense_surface: view {name}: {what} is {np.shape(maps[k])}, depth is {d.shape}")
        m = np.zeros(d.shape, bool)
        m[::stride, ::stride] = True
        m &= (d > 0) & np.isfinite(d)
        if have:
            m &= np.asarray(instance_maps[k]) > 0
        if sigmas is not None:
            m &= np.asarray(sigmas[k]) > 0
        if confs is not None:
            m &= np.asarray(confs[k]) > min_conf
        v, u = np.nonzero(m)
        uv = np.stack([u, v], 1)
        pw = (pixel_rays(uv, K) * d[v, u][:, None]) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        keep = in_box(pw, lo, hi)
        if not have and support_plane is not None:
            keep &= pw @ support_plane[:3] + support_plane[3] > 0.005
        pts.append(pw[keep])
        sig.append(np.asarray(sigmas[k], float)[v, u][keep] if sigmas is not None else np.zeros(int(keep.sum())))
        view.append(np.full(int(keep.sum()), k))
        pix.append(uv[keep])
    P = np.concatenate(pts)
    return FusedCloud(P, np.zeros((len(P), 3)), np.concatenate(sig), np.concatenate(view), np.concatenate(pix),
                      tuple(view_names))


def with_dense_surface(cloud: FusedCloud, dense: FusedCloud) -> FusedCloud:
    """The fused cloud followed by the dense surface's points (the generator's voxel thinning keeps the first
    point per cell, so matched, refined points win where both exist)."""
    if len(dense) == 0:
        return cloud
    return FusedCloud(np.concatenate([cloud.points, dense.points]), np.concatenate([cloud.colors, dense.colors]),
                      np.concatenate([cloud.sigma, dense.sigma]), np.concatenate([cloud.view, dense.view]),
                      np.concatenate([cloud.pixel, dense.pixel]), cloud.view_names)


def depth_obstacles(depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray], T_world_cams: Sequence[np.ndarray],
                    instance_maps: Sequence[Optional[np.ndarray]], cloud_points: np.ndarray,
                    support_plane: Optional[np.ndarray] = None, stride: int = 4, margin_m: float = 0.1) -> np.ndarray:
    """Obstacle points from the dense depth maps: every ``stride``-th pixel with depth, on objects
    (instance > 0) when labelled, else anywhere above the support plane (+5 mm), within ``margin_m`` of the
    cloud's bounding box. The fused cloud keeps only matched, confident pixels; its holes are where the
    fingers would otherwise pass through unseen surface (measured: fewer collisions, AP 74 -> 90 on one
    demo scene)."""
    if len(cloud_points) == 0 or len(depths) == 0:
        return np.zeros((0, 3))
    have = len(instance_maps) == len(depths) and all(m is not None for m in instance_maps)
    masks = [np.asarray(m) > 0 for m in instance_maps] if have else [np.asarray(d) > 0 for d in depths]
    O = background_points(depths, Ks, T_world_cams, masks, stride)
    lo, hi = column_bounds(cloud_points)
    O = O[in_box(O, lo - margin_m, hi + margin_m)]
    if support_plane is not None and len(O):
        O = O[O @ support_plane[:3] + support_plane[3] > 0.005]
    return O


def antipodal_surface(cloud: FusedCloud, depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray],
                      T_world_cams: Sequence[np.ndarray], instance_maps: Sequence[Optional[np.ndarray]],
                      support_plane: Optional[np.ndarray], config: AntipodalConfig = AntipodalConfig(),
                      dense: bool = True, sigmas: Optional[Sequence[np.ndarray]] = None,
                      confs: Optional[Sequence[np.ndarray]] = None) -> tuple[FusedCloud, int]:
    """(grasp surface, number of its points dropped as seen through) for the antipodal generator.

    The surface is the fused cloud, followed (``dense``) by the dense depth's object pixels
    (``dense_surface``); then every point that another view sees through by more than
    ``config.free_space_tol_m`` is dropped (``seen_through``; off at 0)."""
    surf = cloud
    if dense:
        d = dense_surface(depths, Ks, T_world_cams, instance_maps, cloud.points, sigmas, confs,
                          config.dense_min_conf, support_plane, view_names=cloud.view_names,
                          stride=config.dense_stride_px)
        surf = with_dense_surface(cloud, d)
    if config.free_space_tol_m <= 0 or len(surf) == 0:
        return surf, 0
    keep = seen_through(surf.points, depths, Ks, T_world_cams, config.free_space_tol_m,
                        config.free_space_window_px) == 0
    return surf.subset(keep), int(np.count_nonzero(~keep))


def antipodal_obstacles(depths: Sequence[np.ndarray], Ks: Sequence[np.ndarray], T_world_cams: Sequence[np.ndarray],
                        instance_maps: Sequence[Optional[np.ndarray]], cloud_points: np.ndarray,
                        support_plane: Optional[np.ndarray], config: AntipodalConfig = AntipodalConfig()) -> np.ndarray:
    """``depth_obstacles`` less the points another view sees through (as ``antipodal_surface``)."""
    O = depth_obstacles(depths, Ks, T_world_cams, instance_maps, cloud_points, support_plane)
    if config.free_space_tol_m <= 0 or len(O) == 0:
        return O
    return O[seen_through(O, depths, Ks, T_world_cams, config.free_space_tol_m, config.free_space_window_px) == 0]


def grasps_for_views(points: np.ndarray, view: np.ndarray, pixel: np.ndarray,
                     T_world_cams: Sequence[np.ndarray], instance_maps: Sequence[Optional[np.ndarray]] = (),
                     support_plane: Optional[np.ndarray] = None,
                     config: AntipodalConfig = AntipodalConfig(), obstacles: Optional[np.ndarray] = None) -> GraspSet:
    """``generate_grasps`` with object ids from the instance maps and normals facing the cameras."""
    ids = cloud_object_ids(view, pixel, instance_maps) if len(instance_maps) else None
    cams = np.asarray([np.asarray(T)[:3, 3] for T in T_world_cams]) if len(T_world_cams) else None
    gs = generate_grasps(points, ids, view if cams is not None else None, cams, support_plane, config, obstacles)
    if ids is None:
        gs = GraspSet(gs.grasps, gs.messages + ("no instance labels: objects are DBSCAN clusters of the cloud",),
                      gs.stats)
    return gs
