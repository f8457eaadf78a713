"""Refinement of supplied camera poses by feature bundle adjustment, before any dense matching.

Real captures come with poses from a robot's kinematics, a depth-camera tracker or a calibration board. A pose
that is off by a few millimetres or a fraction of a degree shifts a view's epipolar lines by pixels, and a
plane-sweep NCC over 7 x 7 windows, a 1 px round-trip consistency check and every triangulation then pay for it.
Measured on ``../shared/data/tabletop_box`` (5 sampled views at 640 x 480, verified SIFT matches): the supplied
poses put those matches a median 0.33-2.51 px from their epipolar lines, per pair; the refined poses 0.25-0.43
px (``tests/test_frontend_pose_refine.py``).

Steps (:func:`refine_poses`):

1. SIFT keypoints per view (OpenCV), matched on every pair of views (exact nearest neighbours): Lowe ratio
   test, a loose gate on the epipolar distance under the supplied poses (``epipolar_gate_px``), which rejects
   wrong matches without assuming the poses are right to a pixel, then RANSAC on an essential matrix
   (``ransac_px``); a pair left with fewer than ``min_pair_matches`` contributes nothing.
2. Tracks are the connected components of the pairwise match graph (SciPy); a track that holds two
   keypoints of one view is dropped.
   Each track is triangulated (linear, all its views) with the supplied poses; tracks with a point behind a
   camera or a triangulation angle under ``min_track_angle_deg`` are dropped.
3. A GTSAM factor graph, solved by ``LevenbergMarquardtOptimizer`` (C++ factors, no Python in the loop):
   * a ``GenericProjectionFactorCal3_S2`` per observation, Huber (``huber_px``) over a pixel noise
     ``pixel_sigma_px``: intrinsics are held fixed;
   * a ``PriorFactorPose3`` per view at the supplied pose, sigma ``prior_rot_deg`` / ``prior_trans_m`` per axis:
     the prior holds the gauge (where the world is) and the metric scale, which the images alone cannot fix.
4. The result keeps the refined poses only when the median reprojection error of the tracks drops; otherwise
   the supplied poses are returned with the reason (never a silent degradation).

Poses are named by direction: ``T_world_cam`` (camera -> world) in and out, as in :mod:`mg_factor.types`.
GTSAM's ``Pose3`` of a camera is the same camera -> world transform with the same axes (x right, y down,
z forward), so no conversion is needed.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import cv2
import gtsam
import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components

from mg_factor.errors import InputError
from mg_factor.frontends.stereo import sift_features
from mg_factor.geometry import epipolar_distance, fundamental_from_poses
from mg_factor.types import Scene


@dataclass(frozen=True)
class PoseRefineConfig:
    """Feature bundle adjustment of the supplied poses (see the module docstring)."""

    n_features: int = 4000
    """SIFT keypoints per view at most (default 4000)."""
    ratio: float = 0.8
    """Lowe's ratio test: best over second-best descriptor distance below this (default 0.8)."""
    epipolar_gate_px: float = 6.0
    """Matches farther than this from their epipolar line under the supplied poses are rejected, pixels
    (default 6: loose, so that poses a few pixels off still keep their correct matches)."""
    ransac_px: float = 1.0
    """Each pair's matches must also fit one essential matrix (RANSAC, this threshold in pixels), so that a
    wrong match that happens to lie near its epipolar line under the supplied poses is still rejected
    (default 1)."""
    min_pair_matches: int = 20
    """A pair of views with fewer verified matches contributes none: a handful of matches across a wide
    baseline is as likely wrong as right, and would bend the poses (default 20)."""
    min_track_angle_deg: float = 1.0
    """Tracks whose widest pair of rays meets at less than this are dropped: their depth is unconstrained
    (default 1 degree)."""
    pixel_sigma_px: float = 1.0
    """Noise of a keypoint's position, pixels (default 1; SIFT is good to a few tenths on sharp images)."""
    huber_px: float = 1.345
    """Huber threshold in units of ``pixel_sigma_px`` (default 1.345: 95 % efficiency on Gaussian noise)."""
    prior_rot_deg: float = 2.0
    """Sigma of each supplied pose's rotation, degrees per axis (default 2: a loose prior)."""
    prior_trans_m: float = 0.02
    """Sigma of each supplied pose's translation, metres per axis (default 0.02). Together with the rotation
    prior it fixes the gauge and the metric scale."""
    min_tracks: int = 30
    """Fewer verified tracks than this: the supplied poses are kept (reported, default 30)."""
    max_iterations: int = 100
    """LM iterations at most (default 100)."""

    def __post_init__(self):
        for name in ("pixel_sigma_px", "huber_px", "prior_rot_deg", "prior_trans_m", "ransac_px", "epipolar_gate_px"):
            if not getattr(self, name) > 0:
                raise InputError(f"PoseRefineConfig: field '{name}' must be > 0, got {getattr(self, name)}")
        if not 0 < self.ratio < 1 or self.n_features < 8 or self.min_pair_matches < 8:
            raise InputError("PoseRefineConfig: ratio must be in (0, 1), n_features and min_pair_matches >= 8")


@dataclass(frozen=True)
class PoseRefineResult:
    """Refined poses and what the bundle adjustment measured.

    Attributes:
        T_world_cam: per view 4 x 4 camera -> world, refined (or the supplied ones when ``applied`` is False).
        applied: whether the refined poses replaced the supplied ones.
        reason: why not, when ``applied`` is False.
        n_tracks, n_observations: verified tracks and their keypoint observations.
        reproj_before_px, reproj_after_px: median reprojection error of the observations (points triangulated
            with the supplied poses, then jointly refined); None where not computed.
        epipolar_before_px, epipolar_after_px: per pair of views with >= 8 matches, the median distance of the
            verified matches to their epipolar lines ({"a-b": px}).
        rotation_change_deg, translation_change_m: per view, how far its pose moved.
    """

    T_world_cam: tuple
    applied: bool
    reason: str
    n_tracks: int
    n_observations: int
    reproj_before_px: Optional[float]
    reproj_after_px: Optional[float]
    epipolar_before_px: dict = field(default_factory=dict)
    epipolar_after_px: dict = field(default_factory=dict)
    rotation_change_deg: tuple = ()
    translation_change_m: tuple = ()

    def as_dict(self) -> dict:
        return {"applied": self.applied, "reason": self.reason, "n_tracks": self.n_tracks,
                "n_observations": self.n_observations, "reproj_before_px": self.reproj_before_px,
                "reproj_after_px": self.reproj_after_px, "epipolar_before_px": self.epipolar_before_px,
                "epipolar_after_px": self.epipolar_after_px,
                "rotation_change_deg": list(self.rotation_change_deg),
                "translation_change_m": list(self.translation_change_m)}


def _match_pair(fa, fb, F, K_a, K_b, config: PoseRefineConfig) -> np.ndarray:
    """(M, 2) keypoint indices (a, b): ratio test, epipolar gate, essential-matrix RANSAC."""
    (pa, da), (pb, db) = fa, fb
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), np.int64)
    # exact nearest neighbours by one matrix product (deterministic, unlike FLANN's randomised trees, whose
    # different matches moved the refined poses enough to change SGBM's median by 0.6 mm between runs)
    A, B = torch.from_numpy(np.asarray(da, np.float32)), torch.from_numpy(np.asarray(db, np.float32))
    d2 = (A * A).sum(1, keepdim=True) + (B * B).sum(1)[None] - 2.0 * A @ B.T
    best, idx = torch.topk(d2, 2, dim=1, largest=False)
    dist = best.clamp(min=0).sqrt().numpy()
    keep = dist[:, 0] < config.ratio * dist[:, 1]
    pairs = list(zip(np.flatnonzero(keep), idx[:, 0].numpy()[keep]))
    if not pairs:
        return np.zeros((0, 2), np.int64)
    pairs = np.array(pairs, np.int64)
    d = epipolar_distance(F, pa[pairs[:, 0]], pb[pairs[:, 1]])
    pairs = pairs[d < config.epipolar_gate_px]
    if len(pairs) < max(config.min_pair_matches, 8):
        return np.zeros((0, 2), np.int64)
    # essential matrix on normalised coordinates (the two views may have different intrinsics)
    na = cv2.undistortPoints(pa[pairs[:, 0]].reshape(-1, 1, 2), K_a, None).reshape(-1, 2)
    nb = cv2.undistortPoints(pb[pairs[:, 1]].reshape(-1, 1, 2), K_b, None).reshape(-1, 2)
    thr = config.ransac_px / np.sqrt(K_a[0, 0] * K_b[0, 0])
    E, inl = cv2.findEssentialMat(na, nb, np.eye(3), cv2.RANSAC, 0.999, thr)
    if E is None or inl is None:
        return np.zeros((0, 2), np.int64)
    pairs = pairs[inl.ravel().astype(bool)]
    return pairs if len(pairs) >= config.min_pair_matches else np.zeros((0, 2), np.int64)


def _tracks(feats, matches: dict) -> list:
    """Connected components of the (view, keypoint) match graph; a track with two keypoints of one view is
    dropped. Each track: [(view, keypoint index), ...]."""
    offset = np.cumsum([0] + [len(f[0]) for f in feats])
    edges = [np.c_[offset[a] + m[:, 0], offset[b] + m[:, 1]] for (a, b), m in matches.items() if len(m)]
    if not edges:
        return []
    e = np.concatenate(edges)
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(offset[-1], offset[-1]))
    _, label = connected_components(g, directed=False)
    nodes = np.unique(e)
    view = np.searchsorted(offset, nodes, side="right") - 1
    tracks = []
    order = np.argsort(label[nodes], kind="stable")
    for grp in np.split(order, np.flatnonzero(np.diff(label[nodes][order])) + 1):
        v = view[grp]
        if len(grp) >= 2 and len(np.unique(v)) == len(v):
            tracks.append([(int(vi), int(nodes[g_] - offset[vi])) for vi, g_ in zip(v, grp)])
    return tracks


def _triangulate(tracks: list, Ks, Ts) -> np.ndarray:
    """Linear (DLT) triangulation of every track from all its observations; (n_tracks, 3), NaN where the
    solution is at infinity. Tracks of equal length are solved as one batch."""
    P = np.stack([K @ np.linalg.inv(T)[:3] for K, T in zip(Ks, Ts)])
    out = np.full((len(tracks), 3), np.nan)
    lengths = np.array([len(t) for t in tracks])
    for L in np.unique(lengths):
        idx = np.flatnonzero(lengths == L)
        views = np.array([[v for v, _ in tracks[i]] for i in idx])              # (m, L)
        uv = np.array([[p for _, p in tracks[i]] for i in idx])                 # (m, L, 2)
        Pv = P[views]                                                            # (m, L, 3, 4)
        A = np.concatenate([uv[..., :1] * Pv[:, :, 2] - Pv[:, :, 0], uv[..., 1:] * Pv[:, :, 2] - Pv[:, :, 1]], 1)
        X = np.linalg.svd(A)[2][:, -1]                                           # (m, 4)
        ok = np.abs(X[:, 3]) > 1e-12
        out[idx[ok]] = X[ok, :3] / X[ok, 3:]
    return out


def _flatten(tracks: list):
    """Observations as arrays: track index, view, pixel."""
    tid = np.concatenate([np.full(len(t), i) for i, t in enumerate(tracks)])
    view = np.array([v for t in tracks for v, _ in t])
    uv = np.array([p for t in tracks for _, p in t], np.float64).reshape(-1, 2)
    return tid, view, uv


def _reprojection(points: np.ndarray, obs, Ks, Ts) -> np.ndarray:
    """Per observation (``_flatten``) the reprojection error, pixels; inf behind the camera."""
    tid, view, uv = obs
    T_cw = np.stack([np.linalg.inv(T) for T in Ts])
    Xc = np.einsum("nij,nj->ni", T_cw[view, :3, :3], points[tid]) + T_cw[view, :3, 3]
    p = np.einsum("nij,nj->ni", np.stack(Ks)[view], Xc)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(p[:, :2] / p[:, 2:] - uv, axis=1)
    return np.where(Xc[:, 2] > 0, e, np.inf)


def _max_angle_deg(points: np.ndarray, obs, Ts) -> np.ndarray:
    """Per track the widest angle between two of its rays, degrees."""
    tid, view, _ = obs
    C = np.stack([T[:3, 3] for T in Ts])
    rays = points[tid] - C[view]
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    best = np.zeros(len(points))
    for t in np.unique(tid):   # tracks are short (2-8 views): all pairs per track
        r = rays[tid == t]
        c = np.clip(r @ r.T, -1.0, 1.0)
        best[t] = np.degrees(np.arccos(c.min()))
    return best


def _epipolar_medians(scene, feats, matches, Ts) -> dict:
    out = {}
    for (a, b), m in matches.items():
        if len(m) >= 8:
            F = fundamental_from_poses(scene.views[a].K, Ts[a], scene.views[b].K, Ts[b])
            d = epipolar_distance(F, feats[a][0][m[:, 0]], feats[b][0][m[:, 1]])
            out[f"{scene.views[a].name}-{scene.views[b].name}"] = float(np.median(d))
    return out


def _view_groups(n: int, matches: dict) -> list:
    """Connected components of the views under the pairs that kept verified matches."""
    pairs = [(a, b) for (a, b), m in matches.items() if len(m)]
    g = sp.coo_matrix((np.ones(len(pairs)), ([a for a, _ in pairs], [b for _, b in pairs])), shape=(n, n))
    k, label = connected_components(g, directed=False)
    return [np.flatnonzero(label == c).tolist() for c in range(k)]


def refine_poses(scene: Scene, config: PoseRefineConfig = PoseRefineConfig()) -> PoseRefineResult:
    """Bundle-adjust the scene's poses on SIFT tracks with priors at the supplied poses (module docstring)."""
    n = len(scene)
    Ks = [np.asarray(v.K, np.float64) for v in scene.views]
    T0 = [np.asarray(v.T_world_cam, np.float64) for v in scene.views]
    feats = [sift_features(v.rgb, config.n_features) for v in scene.views]
    matches = {}
    for a in range(n):
        for b in range(a + 1, n):
            F = fundamental_from_poses(Ks[a], T0[a], Ks[b], T0[b])
            matches[(a, b)] = _match_pair(feats[a], feats[b], F, Ks[a], Ks[b], config)
    epi_before = _epipolar_medians(scene, feats, matches, T0)
    tracks = [[(v, feats[v][0][k]) for v, k in tr] for tr in _tracks(feats, matches)]
    points = np.zeros((0, 3))
    if tracks:
        points = _triangulate(tracks, Ks, T0)
        obs = _flatten(tracks)
        e = _reprojection(np.nan_to_num(points), obs, Ks, T0)
        worst = np.zeros(len(tracks))
        np.maximum.at(worst, obs[0], np.where(np.isfinite(e), e, 1e9))
        good = (np.isfinite(points).all(1) & (worst <= 2 * config.epipolar_gate_px)
                & (_max_angle_deg(np.nan_to_num(points), obs, T0) >= config.min_track_angle_deg))
        tracks = [t for t, g in zip(tracks, good) if g]
        points = points[good]
    n_obs = int(sum(len(t) for t in tracks))
    keep = lambda reason, before=None, after=None: PoseRefineResult(  # noqa: E731
        tuple(T.copy() for T in T0), False, reason, len(tracks), n_obs, before, after, epi_before, epi_before,
        tuple(0.0 for _ in range(n)), tuple(0.0 for _ in range(n)))
    if len(tracks) < config.min_tracks:
        return keep(f"only {len(tracks)} verified feature tracks (< {config.min_tracks}): supplied poses kept")
    groups = _view_groups(n, matches)
    if len(groups) > 1:
        names = " | ".join(", ".join(scene.views[k].name for k in g) for g in groups)
        return keep(f"the verified matches split the views into {len(groups)} groups ({names}): a bundle "
                    "adjustment can only move the groups against each other within their priors, so the "
                    "supplied poses are kept")
    obs = _flatten(tracks)
    before = float(np.median(_reprojection(points, obs, Ks, T0)))

    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    X_ = lambda i: gtsam.symbol("x", i)  # noqa: E731
    L_ = lambda j: gtsam.symbol("l", j)  # noqa: E731
    pix_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(config.huber_px),
                                               gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma_px))
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, np.radians(config.prior_rot_deg)),
                                                         np.full(3, config.prior_trans_m)])
    cals = [gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]) for K in Ks]
    for i in range(n):
        values.insert(X_(i), gtsam.Pose3(T0[i]))
        graph.add(gtsam.PriorFactorPose3(X_(i), gtsam.Pose3(T0[i]), prior_noise))
    for j, (track, X) in enumerate(zip(tracks, points)):
        values.insert(L_(j), gtsam.Point3(*X))
        for v, uv in track:
            graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*uv), pix_noise, X_(v), L_(j), cals[v]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    try:
        est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except RuntimeError as e:  # a cheirality exception or an indeterminant system: keep the supplied poses
        return keep(f"bundle adjustment failed ({str(e).splitlines()[0]}): supplied poses kept", before)
    T1 = [est.atPose3(X_(i)).matrix() for i in range(n)]
    P1 = np.array([est.atPoint3(L_(j)) for j in range(len(tracks))], np.float64).reshape(-1, 3)
    after = float(np.median(_reprojection(P1, obs, Ks, T1)))
    if not after < before:
        return keep(f"bundle adjustment did not lower the reprojection error ({before:.2f} -> {after:.2f} px): "
                    "supplied poses kept", before, after)
    rot = tuple(float(np.degrees(np.linalg.norm(cv2.Rodrigues(T0[i][:3, :3].T @ T1[i][:3, :3])[0])))
                for i in range(n))
    trans = tuple(float(np.linalg.norm(T1[i][:3, 3] - T0[i][:3, 3])) for i in range(n))
    return PoseRefineResult(tuple(T1), True, "", len(tracks), n_obs, before, after, epi_before,
                            _epipolar_medians(scene, feats, matches, T1), rot, trans)


def with_refined_poses(scene: Scene, result: PoseRefineResult) -> Scene:
    """The scene with ``result``'s poses (the same scene when the refinement was not applied)."""
    if not result.applied:
        return scene
    return replace(scene, views=tuple(replace(v, T_world_cam=T) for v, T in zip(scene.views, result.T_world_cam)))
