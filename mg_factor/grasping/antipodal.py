"""Weight-free antipodal grasp generator on a fused cloud (``mg-factor grasps``).

1. The cloud is thinned on a ``voxel_m`` grid (one representative point per cell), Open3D's statistical
   outlier removal drops points far from their neighbours (``outlier_neighbors``), and Open3D estimates
   normals, oriented towards the camera that observed each point (``camera_centers``) or, without cameras,
   away from the point's object centroid.
2. Per object (segmentation ids per point; without them Open3D DBSCAN clusters stand in), seed points p1
   are drawn and the ray p1 - s n1 is followed through the object: the nearest point p2 of the same object
   within ``line_radius_m`` of the ray (on the first surface it meets) with the smallest contact angles -- between the closing axis a = (p2 - p1)/|.|
   and the inward normal -n1 at p1, and between a and the outward normal n2 at p2 -- are both within the
   friction cone arctan(``friction_mu``), forms an antipodal pair.
3. Each pair gives ``n_approach`` approach directions around its axis; for each, the smallest GraspNet depth
   (0.01-0.04 m) whose fingers and palm (graspnetAPI's boxes, ``mg_factor.grasping.gripper``) hold no cloud
   point and stay above the support plane, and whose closing region holds at least ``min_points`` points,
   is kept. The jaws' fingertip line passes through the pair's midpoint (``t = c - depth * x``), where
   graspnetAPI's evaluation closes dex-net's jaws. Width = contact distance + 2 ``clearance_m`` (<= 0.1 m).
4. NMS as graspnetAPI's ``GraspGroup.nms`` (0.03 m, 30 degrees).

``score`` (column 0) = (1 - tan(alpha)/mu) * (1 - w_a (1 + x.up) / 2): alpha is the larger contact angle
measured on the cloud's normals, so tan(alpha) is the friction coefficient the grasp needs and the first
factor is the share of the cone left unused (1 = perfectly antipodal, 0 = on the cone's edge); the second
factor (``approach_weight`` w_a = 0.1, only with a support plane) prefers approaching from above, so that
ties between approach directions of one pair resolve towards the robot-friendly one. The per-point sigma
does **not** enter ``score``; ``mg_factor.grasping.selection`` ranks or filters by it separately.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from mg_factor.errors import InputError
from mg_factor.geometry import cell_keys, column_bounds, in_box
from mg_factor.grasping.collision import box_counts
from mg_factor.grasping.gripper import EMPTY, GripperGeometry, box_corners, grasp_rows, nms


@dataclass(frozen=True)
class AntipodalConfig:
    """Antipodal generator settings (lengths in metres)."""

    voxel_m: float = 0.004
    """Working-cloud voxel for normals, pairing and the collision check (default 0.004)."""
    normal_radius_m: float = 0.015
    """Open3D hybrid normal search radius (default 0.015; 0.01 follows reconstruction noise, measured on
    pixel-noise clouds: AP 64 vs 84 on one scene)."""
    normal_max_nn: int = 30
    """Open3D hybrid normal search neighbour cap (default 30)."""
    outlier_neighbors: int = 20
    """Open3D statistical outlier removal on the working cloud before normals: a point whose mean distance
    to its ``outlier_neighbors`` nearest points exceeds the cloud's mean by ``outlier_std_ratio`` standard
    deviations is dropped, as a contact and as an obstacle (default 20; 0 = off). Reconstruction outliers
    (heavy-tailed depth errors, flying pixels) otherwise sit in the fingers' path and veto every grasp
    around them; measured in docs/grasps.md."""
    outlier_std_ratio: float = 1.0
    """Standard-deviation ratio of the outlier removal (default 1.0; 2.0 kept too many outliers on
    heavy-tailed clouds, docs/grasps.md)."""
    dense_min_conf: float = 3.0
    """Pixels of the dense depth maps join the grasp surface only with C_hat above this (``FuseConfig.tau_c``'s
    default, 3.0), see ``mg_factor.grasping.scene.dense_surface``."""
    dense_stride_px: int = 1
    """Every this-many-th row and column of the dense depth maps joins the grasp surface (default 1)."""
    free_space_tol_m: float = 0.005
    """Grasp-surface points and depth obstacles that another view sees through by more than this are dropped
    (``mg_factor.geometry.seen_through``; default 0.005; 0 = off). Flying pixels, bled edges and
    heavy-tailed depth errors in front of a surface otherwise veto the grasps around them. Measured over
    eight simulator families, seeds 0-2 (docs/grasps.md): AB's AP 79.8 -> 91.4 (mixed 38.0 -> 91.7); 4, 6
    and 10 mm gave 92.4, 90.7, 88.8; a sigma-scaled tolerance lost mixed (70.9), whose sigmas are inflated."""
    free_space_window_px: int = 3
    """The other view's depth is the minimum over this window around the projection (default 3), so that a
    point on a silhouette is not seen through by the background next to it."""
    friction_mu: float = 0.5
    """Friction cone of the pair test: both contact angles <= arctan(mu) (default 0.5, 26.6 degrees)."""
    max_variation_quantile: float = 0.8
    """Contacts need a locally flat surface: their surface variation lambda_min / sum(lambda) must not exceed
    this quantile of the cloud's own variations (default 0.8). Edges and corners score highest and their
    normals point between the faces; a quantile, not a fixed value, because reconstruction noise raises
    every point's variation (the median is 0.02 on exact samples, 0.17 on pixel-noise clouds)."""
    line_radius_m: float = 0.004
    """Largest distance of p2 from the ray through p1 along -n1 (default 0.004)."""
    min_contact_distance_m: float = 0.004
    """Smallest contact distance |p2 - p1| (default 0.004)."""
    clearance_m: float = 0.01
    """Finger clearance each side: width = |p2 - p1| + 2 clearance, capped at the maximum width (default 0.01)."""
    min_clearance_m: float = 0.003
    """Smallest clearance each side when the cap bites (default 0.003)."""
    n_seeds: int = 2000
    """Seed contacts per scene, shared among objects by point count, at least 30 each (default 2000)."""
    n_approach: int = 12
    """Approach directions per pair, evenly around the closing axis (default 12)."""
    max_pairs_per_object: int = 120
    """Pairs kept per object (lowest contact angle first, one per ``pair_voxel_m`` cell) (default 120)."""
    pair_voxel_m: float = 0.004
    """Cell on which near-duplicate pair midpoints are merged (default 0.004)."""
    min_points: int = 10
    """Working-cloud points required in the closing region (graspnetAPI's empty threshold, default 10)."""
    collision_points: int = 1
    """Working-cloud points inside a finger or the palm that make a collision (default 1)."""
    plane_clearance_m: float = 0.003
    """Fingers and palm must stay this far above the support plane (default 0.003: reconstructed tables are
    a few mm off, and graspnetAPI's table block has points on its top face)."""
    approach_weight: float = 0.1
    """w_a in the score: preference for approaching from above, only with a support plane (default 0.1)."""
    nms_translation_m: float = 0.03
    """NMS translation threshold (graspnetAPI: 0.03)."""
    nms_rotation_deg: float = 30.0
    """NMS rotation threshold, degrees (graspnetAPI: 30)."""
    max_grasps: int = 1000
    """Grasps returned at most, best first (default 1000)."""
    min_object_points: int = 20
    """Objects with fewer working-cloud points get no grasps (a message says so) (default 20)."""
    seed: int = 0
    """Seed of the seed-point draw (deterministic output)."""
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    """GraspNet gripper geometry."""


@dataclass(frozen=True)
class GraspSet:
    """Generated grasps and what happened.

    Attributes:
        grasps: N x 17 GraspGroup array in the cloud's (world) frame, best first (empty when none).
        messages: human-readable notes (too few points, objects without a valid grasp, ...).
        stats: counts per stage and timings (JSON-ready).
    """

    grasps: np.ndarray
    messages: tuple[str, ...] = ()
    stats: dict = field(default_factory=dict)


def _check(config: AntipodalConfig) -> None:
    c = config
    if not (c.voxel_m > 0 and c.normal_radius_m > 0 and c.friction_mu > 0 and c.line_radius_m > 0):
        raise InputError("AntipodalConfig: voxel_m, normal_radius_m, friction_mu, line_radius_m must be > 0")
    if c.n_seeds < 1 or c.n_approach < 1 or c.max_pairs_per_object < 1 or c.max_grasps < 1:
        raise InputError("AntipodalConfig: n_seeds, n_approach, max_pairs_per_object, max_grasps must be >= 1")
    if c.dense_stride_px < 1:
        raise InputError("AntipodalConfig: dense_stride_px must be >= 1")
    if not c.free_space_tol_m >= 0 or c.free_space_window_px < 1:
        raise InputError("AntipodalConfig: free_space_tol_m must be >= 0 and free_space_window_px >= 1")
    if c.outlier_neighbors < 0 or not c.outlier_std_ratio > 0:
        raise InputError("AntipodalConfig: outlier_neighbors must be >= 0 and outlier_std_ratio > 0")
    if not 0 < c.max_variation_quantile <= 1:
        raise InputError("AntipodalConfig: max_variation_quantile must be in (0, 1]")
    if not 0 <= c.approach_weight < 1 or c.clearance_m < c.min_clearance_m or c.min_clearance_m < 0:
        raise InputError("AntipodalConfig: 0 <= approach_weight < 1 and clearance_m >= min_clearance_m >= 0 required")


def voxel_representatives(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Index of one point (the first) per occupied ``voxel_m`` cell, sorted."""
    lin = cell_keys(points, voxel_m)
    n = len(points)
    if (float(lin.max()) + 1.0) * n >= 2.0 ** 62:
        _, first = np.unique(lin, return_index=True)     # stable: the first point of each cell
        return np.sort(first)
    # cell-major, then point index, in one int64: a plain sort (1.4x faster than unique's stable argsort)
    # puts each cell's first point at the head of its run
    s = np.sort(lin * n + np.arange(n))
    cell = s // n
    head = np.r_[True, cell[1:] != cell[:-1]]
    return np.sort(s[head] - cell[head] * n)


def estimate_normals(points: np.ndarray, radius: float, max_nn: int) -> tuple[np.ndarray, np.ndarray]:
    """Open3D normals and the surface variation lambda_min / sum(lambda) of the same neighbourhoods
    (0 on a plane, about 0.1-0.3 at edges and corners, where a normal says little about the contact)."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn)
    pcd.estimate_covariances(param)
    ev = np.linalg.eigvalsh(np.asarray(pcd.covariances))
    variation = ev[:, 0] / np.maximum(ev.sum(axis=1), 1e-18)
    pcd.estimate_normals(param)
    return np.asarray(pcd.normals).copy(), variation


def cluster_objects(points: np.ndarray, eps: float = 0.01, min_points: int = 10) -> np.ndarray:
    """Object ids 1..K from Open3D DBSCAN (0 = noise), for clouds without segmentation."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pcd.cluster_dbscan(eps=eps, min_points=min_points), np.int64) + 1


def _find_pairs(P: np.ndarray, N: np.ndarray, seeds: np.ndarray, config: AntipodalConfig, smax: float):
    """(i, j, alpha) of antipodal pairs with seed i, for one object's points P and outward normals N.

    The ray p1 - s n1 is sampled every ``line_radius_m``; the nearest object point of each sample (within
    ``line_radius_m``) is a candidate p2; of the candidates inside the cone on the first surface the ray
    meets, the most antipodal one wins."""
    tree = cKDTree(P)
    step = config.line_radius_m
    s = np.arange(config.min_contact_distance_m, smax + 1e-9, step)
    a0 = -N[seeds]                                                            # S x 3 inward
    samples = P[seeds][:, None, :] + s[None, :, None] * a0[:, None, :]        # S x L x 3
    dist, j = tree.query(samples.reshape(-1, 3), k=1, distance_upper_bound=step, workers=1)
    j = j.reshape(len(seeds), len(s))
    found = np.isfinite(dist.reshape(len(seeds), len(s)))
    j = np.where(found, j, 0)
    v = P[j] - P[seeds][:, None, :]
    nv = np.linalg.norm(v, axis=2)
    ok = found & (nv > config.min_contact_distance_m)
    axis = v / np.maximum(nv, 1e-12)[..., None]
    cos1 = np.einsum("slk,sk->sl", axis, a0)
    cos2 = np.einsum("slk,slk->sl", N[j], axis)
    alpha = np.arccos(np.clip(np.minimum(cos1, cos2), -1, 1))
    ok &= alpha <= np.arctan(config.friction_mu)
    has = ok.any(axis=1)
    # the most antipodal candidate of the first surface the ray meets (within 1 cm beyond its first hit)
    first_s = s[np.argmax(ok, axis=1)]
    ok &= s[None, :] <= first_s[:, None] + 0.01
    best = np.argmin(np.where(ok, alpha, np.inf), axis=1)
    r = np.flatnonzero(has)
    return [(int(seeds[k]), int(j[k, best[k]]), float(alpha[k, best[k]])) for k in r]


def _thin_pairs(P: np.ndarray, pairs: list, config: AntipodalConfig) -> list:
    """Best pair (lowest alpha) per ``pair_voxel_m`` cell of the midpoint and axis half-space, capped."""
    if not pairs:
        return []
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    alpha = np.array([p[2] for p in pairs])
    mid = (P[i] + P[j]) / 2
    axis = P[j] - P[i]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    # axis direction up to sign, coarsely binned, so crossing pairs through one midpoint both survive
    sgn = np.where(axis[np.arange(len(axis)), np.argmax(np.abs(axis), axis=1)] < 0, -1.0, 1.0)
    abin = np.floor((axis * sgn[:, None] + 1) * 2).astype(np.int64)
    key = np.concatenate([np.floor(mid / config.pair_voxel_m).astype(np.int64), abin], axis=1)
    order = np.lexsort((alpha,) + tuple(key.T[::-1]))
    ks = key[order]
    first = np.r_[True, np.any(ks[1:] != ks[:-1], axis=1)]
    best = order[first]
    best = best[np.argsort(alpha[best], kind="stable")][: config.max_pairs_per_object]
    return [pairs[b] for b in best]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross costs ~0.3 ms per call on these tiny arrays)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _row_norms(a: np.ndarray) -> np.ndarray:
    return np.array([np.linalg.norm(r) for r in a], np.float64)


_FINGERTIPS = np.r_[4:8, 12:16]
"""Rows of ``box_corners`` whose x is the depth (the fingertips); the others do not depend on it."""


def _reach(geom: GripperGeometry, width: float) -> float:
    """Radius around the closing centre that holds every box of a gripper of this width."""
    return float(np.sqrt((max(geom.depths) + geom.depth_base + geom.finger_width) ** 2
                         + (width / 2 + geom.finger_width) ** 2 + (geom.height / 2) ** 2))


def _grasps_for_pairs(p1: np.ndarray, p2: np.ndarray, alpha: np.ndarray, obj_id, P_near: np.ndarray, plane,
                      config: AntipodalConfig) -> np.ndarray:
    """GraspGroup rows of antipodal pairs (p1[i], p2[i]) with contact angles alpha[i] (P x 3, P x 3, P): per
    pair and approach direction around its axis, the smallest collision-free depth (pair-major, then
    approach; may be 0 rows).

    ``P_near``: the obstacle points, or any subset holding every one within ``_reach`` of each pair's
    centre (the boxes lie inside that ball, so the counts are the same)."""
    geom = config.gripper
    c = (p1 + p2) / 2
    # row norms one by one: np.linalg.norm of a vector (a dot product) and of an axis (a sum of squares)
    # differ in the last bit, and equal scores of mirror-image approaches must stay equal
    dist = _row_norms(p2 - p1)
    y = (p2 - p1) / dist[:, None]
    width = np.minimum(geom.max_width, dist + 2 * config.clearance_m)
    room = width >= dist + 2 * config.min_clearance_m                   # the opening clears both contacts
    ref = np.where((np.abs(y[:, 2]) < 0.9)[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    u = _cross(y, ref)
    u /= _row_norms(u)[:, None]
    v = _cross(y, u)
    th = 2 * np.pi * np.arange(config.n_approach) / config.n_approach
    X = np.cos(th)[None, :, None] * u[:, None] + np.sin(th)[None, :, None] * v[:, None]   # P x K x 3 approaches
    yk = np.broadcast_to(y[:, None], X.shape)
    Z = _cross(X, yk)
    R = np.stack([X, yk, Z], axis=3)                                     # P x K x 3 x 3, columns x, y, z
    up = None if plane is None else np.asarray(plane[:3], float)
    active = np.broadcast_to(room[:, None], X.shape[:2])
    if up is not None:
        # from below: always in the table (one product per pair and per grasp below, as the per-pair code had
        # it: a stacked product rounds differently, and the output must not depend on the batching)
        active = active & np.stack([Xp @ up < 0.5 for Xp in X])
    depths = np.asarray(sorted(geom.depths))
    n_col, n_in = box_counts(np.ascontiguousarray(P_near, np.float64), c, y, X, Z, np.ascontiguousarray(active),
                             width / 2, geom.finger_width, geom.depth_base, geom.height / 2, depths)
    ok = (n_col < config.collision_points) & (n_in >= config.min_points) & active[..., None]   # P x K x D
    if up is not None:
        corners = np.repeat(np.stack([box_corners(w, depths[0], geom) for w in width])[:, None], len(depths), 1)
        corners[:, :, _FINGERTIPS, 0] = depths[:, None]                   # P x D x 24 x 3 (gripper frame)
        # world corner = R (corner) + c - d x  ->  height above the plane = corner . (R^T up) + ...
        g = np.einsum("pkij,i->pkj", R, up)
        h = (np.einsum("pdnj,pkj->pkdn", corners, g) + (c @ up + plane[3])[:, None, None, None]
             - depths[None, None, :, None] * g[..., 0][..., None, None])
        ok &= h.min(axis=3) >= config.plane_clearance_m
    pk = np.nonzero(ok.any(axis=2))
    if len(pk[0]) == 0:
        return EMPTY
    d = depths[np.argmax(ok[pk], axis=1)]                                # the smallest free depth
    Rk, pi = R[pk], pk[0]
    score = 1.0 - np.tan(alpha[pi]) / config.friction_mu
    if up is not None:
        score = score * (1.0 - config.approach_weight * (1.0 + np.array([float(x @ up) for x in Rk[:, :, 0]])) / 2)
    return grasp_rows(score, width[pi], d, Rk, c[pi] - d[:, None] * Rk[:, :, 0], obj_id, geom.height)


def check_cloud_inputs(who: str, points, object_ids, support_plane, min_points: int):
    """Validation shared by the grasp detectors: (P0 N x 3, unit support plane or None, message or None).

    A cloud with fewer than ``min_points`` finite points is not an error: it gives a message and no grasps.
    Wrongly shaped ``object_ids`` or an invalid ``support_plane`` is an ``InputError`` naming ``who``.
    """
    P0 = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P0) < min_points or not np.all(np.isfinite(P0)):
        return P0, None, f"cloud has {len(P0)} points (need >= {min_points} finite points): no grasps"
    if object_ids is not None and np.shape(object_ids) != (len(P0),):
        raise InputError(f"{who}: object_ids has shape {np.shape(object_ids)}, expected ({len(P0)},)")
    plane = None
    if support_plane is not None:
        plane = np.asarray(support_plane, np.float64).reshape(4)
        nn = np.linalg.norm(plane[:3])
        if not nn > 0 or not np.all(np.isfinite(plane)):
            raise InputError(f"{who}: support_plane must be a finite (nx, ny, nz, d) with n != 0")
        plane = plane / nn
    return P0, plane, None


def generate_grasps(points: np.ndarray, object_ids: Optional[np.ndarray] = None,
                    view: Optional[np.ndarray] = None, camera_centers: Optional[np.ndarray] = None,
                    support_plane: Optional[np.ndarray] = None,
                    config: AntipodalConfig = AntipodalConfig(),
                    obstacles: Optional[np.ndarray] = None) -> GraspSet:
    """Antipodal grasps on a world-frame cloud.

    Args:
        points: N x 3 world points (e.g. ``FusedCloud.points``).
        object_ids: N int object id per point (0 = background: no grasps, still an obstacle); None:
            DBSCAN clusters.
        view: N source view index per point (``FusedCloud.view``), to orient normals towards
            ``camera_centers`` (V x 3 world camera centres).
        support_plane: (n, d) of the table, n.p + d = 0 with n towards the objects; the gripper must stay
            above it. None: no table (only cloud points are obstacles).
        config: generator settings.
        obstacles: optional M x 3 further world points the fingers and palm must avoid (e.g. all pixels of
            the dense depth maps, which fill the fused cloud's holes); thinned on the same voxel.
    Returns:
        ``GraspSet`` (an empty array with a message when the cloud or an object is too sparse).
    """
    _check(config)
    t0 = time.perf_counter()
    msgs: list[str] = []
    P0, support_plane, msg = check_cloud_inputs("generate_grasps", points, object_ids, support_plane,
                                                config.min_object_points)
    stats: dict = {"n_points": len(P0)}
    if msg:
        msgs.append(msg)
        return GraspSet(EMPTY.copy(), tuple(msgs), stats)
    keep = voxel_representatives(P0, config.voxel_m)
    if config.outlier_neighbors > 0 and len(keep) > config.outlier_neighbors:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P0[keep]))
        _, inliers = pcd.remove_statistical_outlier(config.outlier_neighbors, config.outlier_std_ratio)
        stats["n_outliers"] = int(len(keep) - len(inliers))
        keep = keep[np.sort(np.asarray(inliers, np.int64))]
    P = P0[keep]
    ids = (cluster_objects(P) if object_ids is None else np.asarray(object_ids, np.int64)[keep])
    N, variation = estimate_normals(P, config.normal_radius_m, config.normal_max_nn)
    flat = variation <= np.quantile(variation, config.max_variation_quantile)
    stats["n_working"] = len(P)
    t_norm = time.perf_counter()

    P_obs = P
    if obstacles is not None and len(obstacles):
        O = np.asarray(obstacles, np.float64).reshape(-1, 3)
        O = O[np.all(np.isfinite(O), axis=1)]
        if len(O):
            P_obs = np.concatenate([P, O[voxel_representatives(O, config.voxel_m)]])
    stats["n_obstacle_points"] = len(P_obs)
    rng = np.random.default_rng(config.seed)
    geom = config.gripper
    smax = geom.max_width - 2 * config.min_clearance_m
    objects = [o for o in np.unique(ids) if o > 0]
    counts = {o: int(np.count_nonzero(ids == o)) for o in objects}
    total = max(1, sum(counts.values()))
    rows, n_pairs = [], 0
    for o in objects:
        sel = np.flatnonzero(ids == o)
        if len(sel) < config.min_object_points:
            msgs.append(f"object {o}: {len(sel)} points (need >= {config.min_object_points}): no grasps")
            continue
        Po, No = P[sel], N[sel].copy()
        if camera_centers is not None and view is not None:
            cams = np.asarray(camera_centers, float)[np.asarray(view)[keep][sel]]
            flip = np.einsum("ij,ij->i", No, cams - Po) < 0
        else:
            flip = np.einsum("ij,ij->i", No, Po - Po.mean(axis=0)) < 0
        No[flip] *= -1
        n_seed = min(len(sel), max(30, int(round(config.n_seeds * counts[o] / total))))
        seeds = np.sort(rng.choice(len(sel), n_seed, replace=False))
        seeds = seeds[flat[sel][seeds]]
        pairs = [p for p in _find_pairs(Po, No, seeds, config, smax) if flat[sel][p[1]]]
        pairs = _thin_pairs(Po, pairs, config)
        n_pairs += len(pairs)
        obj_rows = EMPTY
        if pairs:
            ij = np.array([[i, j] for i, j, _ in pairs])
            # the obstacles near this object's contacts, once: a box test over them is up to 1.8x faster
            # than a k-d tree ball query and gather per pair (same output; docs/grasps.md)
            ends = Po[ij.ravel()]
            r = _reach(geom, geom.max_width)
            lo, hi = column_bounds(ends)
            near = P_obs[in_box(P_obs, lo - r, hi + r, closed=True)]
            obj_rows = _grasps_for_pairs(Po[ij[:, 0]], Po[ij[:, 1]], np.array([a for _, _, a in pairs]), o, near,
                                         support_plane, config)
        if len(obj_rows):
            rows.append(obj_rows)
        else:
            msgs.append(f"object {o}: no valid grasp ({len(pairs)} antipodal pairs, none collision-free)")
    t_pairs = time.perf_counter()
    if not rows:
        if not objects:
            msgs.append("no object points (all object ids are 0): no grasps")
        stats.update(n_pairs=n_pairs, n_candidates=0, n_grasps=0, seconds=time.perf_counter() - t0)
        return GraspSet(EMPTY.copy(), tuple(msgs), stats)
    G = np.concatenate(rows)
    kept = nms(G, config.nms_translation_m, np.deg2rad(config.nms_rotation_deg))[: config.max_grasps]
    out = G[kept]
    stats.update(n_objects=len(objects), n_pairs=n_pairs, n_candidates=len(G), n_grasps=len(out),
                 seconds_normals=t_norm - t0, seconds_pairs_and_collision=t_pairs - t_norm,
                 seconds=time.perf_counter() - t0)
    return GraspSet(out, tuple(msgs), stats)
