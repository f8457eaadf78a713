"""Stage 2 (paper §III-B): triangulation-based metric scale recovery, and the pose-alignment baseline.

For every view we pick its best-matched neighbour (largest summed correspondence confidence); the
union of these pairs is the minimal pair set covering all views. Each pair's valid correspondences
are triangulated with the known poses through pycolmap (two-view DLT on normalised image points),
points are gated (positive depth in both cameras, triangulation angle, reprojection error), and the
metric depth of every triangulated point in each camera is compared with the aggregated up-to-scale
depth ``Z_hat`` at the matched pixel. The per-view scale is either the paper's ratio of sums
(``sum Z_tri / sum Z_hat``) or, by default, the median of per-point ratios, which ignores the share
of confident outlier matches a real matcher produces.
"""
from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Literal, Sequence

import cv2
import numpy as np
import pycolmap

from mg_factor.errors import DegenerateError
from mg_factor.types import Correspondences, DepthMaps, PairPrediction, Scene, backproject, invert_rigid, \
    pixel_grid, project, transform

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ScaleConfig:
    """Triangulation-based scale recovery."""

    estimator: Literal["median", "ratio_of_sums"] = "median"
    """'ratio_of_sums' is the paper's s_i = sum Z_tri / sum Z_hat; 'median' (default) is the median of
    per-point ratios Z_tri / Z_hat, robust to confident outlier matches."""
    max_points_per_pair: int = 1000
    """Triangulate at most this many correspondences per selected pair (random, seeded subset): scale is
    a single number per view and a thousand points pin it to ~0.05 %, while each pycolmap call costs 3-10 us."""
    min_triangulation_angle_deg: float = 2.0
    """Points seen under a smaller ray angle are too depth-uncertain to ground the scale (degrees)."""
    max_reprojection_error_px: float = 2.0
    """Triangulated points reprojecting further than this from either match are dropped (pixels)."""
    min_baseline_ratio: float = 0.02
    """A pair whose baseline is below this fraction of the median scene depth is degenerate (pure rotation)."""
    min_points_per_view: int = 20
    """A view needs at least this many gated points to get a scale; otherwise DegenerateError."""
    seed: int = 0
    """Seed for the point subset."""


@dataclass(frozen=True)
class ScaleResult:
    """Per-view scales and diagnostics.

    Attributes:
        scales: s_i per view (metres per unit of Z_hat).
        pairs: the selected (i, j) pairs, i < j.
        n_points: gated triangulated points used per view.
        skipped_pairs: [(i, j, reason)] pairs that could not be used.
        tri_depth: {(i, j): (uv_i, uv_j, z_tri_i, z_tri_j)} of the gated points (for tests/plots).
    """

    scales: tuple[float, ...]
    pairs: tuple[tuple[int, int], ...]
    n_points: tuple[int, ...]
    skipped_pairs: tuple = ()
    tri_depth: dict = field(default_factory=dict, repr=False)


def pair_strengths(matches: Sequence[Correspondences]) -> dict:
    """Summed correspondence confidence per unordered pair."""
    s: dict = defaultdict(float)
    for m in matches:
        s[(min(m.i, m.j), max(m.i, m.j))] += float(m.conf.sum())
    return dict(s)


def select_pairs(matches: Sequence[Correspondences], n_views: int, scene: Scene | None = None,
                 config: ScaleConfig = ScaleConfig()) -> tuple[list[tuple[int, int]], list]:
    """For each view, its best-matched neighbour; returns (unique pairs i<j, [(i, j, reason) skipped])."""
    strength = pair_strengths(matches)
    skipped = []
    if scene is not None:  # degenerate baselines never count as "best matched"
        for (i, j) in list(strength):
            reason = baseline_problem(scene, i, j, config)
            if reason:
                skipped.append((i, j, reason))
                del strength[(i, j)]
    pairs = set()
    for i in range(n_views):
        cand = [(s, p) for p, s in strength.items() if i in p and s > 0]
        if not cand:
            names = f"view {i}" if scene is None else f"view {i} ('{scene.views[i].name}')"
            raise DegenerateError(f"{names} shares no usable correspondences with any other view "
                                  f"(after tau_Q filtering{'; skipped: ' + str(skipped) if skipped else ''})")
        pairs.add(max(cand)[1])
    return sorted(pairs), skipped


def baseline_problem(scene: Scene, i: int, j: int, config: ScaleConfig) -> str:
    """Empty string if the pair's baseline is usable, else the reason."""
    vi, vj = scene.views[i], scene.views[j]
    b = float(np.linalg.norm(vi.center_world - vj.center_world))
    depth_ref = typical_depth(scene)
    if b < config.min_baseline_ratio * depth_ref:
        return (f"baseline {b * 1000:.1f} mm between '{vi.name}' and '{vj.name}' is below "
                f"{config.min_baseline_ratio:.0%} of the typical depth {depth_ref:.2f} m (near pure rotation): "
                "triangulation is degenerate")
    return ""


def typical_depth(scene: Scene) -> float:
    """Median camera distance to the point nearest all optical axes, metres (no depth map needed)."""
    # Distance from the cameras to the point closest to all optical axes: a depth scale without any depth map.
    A, b = np.zeros((3, 3)), np.zeros(3)
    for v in scene.views:
        d = v.T_world_cam[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ v.center_world
    try:
        x = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        return 1.0
    return float(np.median([np.linalg.norm(x - v.center_world) for v in scene.views]))


def triangulate_pair(scene: Scene, m: Correspondences, config: ScaleConfig, rng: np.random.Generator):
    """Triangulate (a subset of) one pair's matches with pycolmap; returns gated (idx, z_i, z_j)."""
    vi, vj = scene.views[m.i], scene.views[m.j]
    idx = np.arange(len(m))
    if len(idx) > config.max_points_per_pair:
        idx = np.sort(rng.choice(idx, config.max_points_per_pair, replace=False))
    T_ci_w, T_cj_w = invert_rigid(vi.T_world_cam), invert_rigid(vj.T_world_cam)
    P_i, P_j = T_ci_w[:3], T_cj_w[:3]
    xi = backproject(m.uv_i[idx], np.ones(len(idx)), vi.K)[:, :2]
    xj = backproject(m.uv_j[idx], np.ones(len(idx)), vj.K)[:, :2]
    X = np.full((len(idx), 3), np.nan)
    for k in range(len(idx)):
        p = pycolmap.triangulate_point(P_i, P_j, xi[k], xj[k])
        if p is not None:
            X[k] = np.asarray(p).ravel()
    ok = np.all(np.isfinite(X), axis=1)
    Xi, Xj = transform(T_ci_w, np.nan_to_num(X)), transform(T_cj_w, np.nan_to_num(X))
    ok &= (Xi[:, 2] > 0) & (Xj[:, 2] > 0)
    ri, rj = vi.center_world - np.nan_to_num(X), vj.center_world - np.nan_to_num(X)
    cosang = np.sum(ri * rj, 1) / np.maximum(np.linalg.norm(ri, axis=1) * np.linalg.norm(rj, axis=1), 1e-12)
    ok &= cosang < np.cos(np.deg2rad(config.min_triangulation_angle_deg))
    ui, _ = project(Xi, vi.K)
    uj, _ = project(Xj, vj.K)
    err = np.maximum(np.linalg.norm(ui - m.uv_i[idx], axis=1), np.linalg.norm(uj - m.uv_j[idx], axis=1))
    ok &= err < config.max_reprojection_error_px
    return idx[ok], Xi[ok, 2], Xj[ok, 2]


def lookup_nearest(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel lookup (no interpolation across depth edges)."""
    H, W = img.shape[:2]
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1)
    return img[v, u]


def recover_scales(scene: Scene, zhat: DepthMaps, matches: Sequence[Correspondences],
                   config: ScaleConfig = ScaleConfig()) -> ScaleResult:
    """Per-view metric scale from triangulation with known poses (paper eqs. 5-7)."""
    n = len(scene)
    pairs, skipped = select_pairs(matches, n, scene, config)
    by_pair: dict = defaultdict(list)
    for m in matches:
        by_pair[(min(m.i, m.j), max(m.i, m.j))].append(m if m.i < m.j else m.swapped())
    rng = np.random.default_rng(config.seed)
    tri, num, den, ratios = {}, defaultdict(float), defaultdict(float), defaultdict(list)
    for (i, j) in pairs:
        ms = by_pair[(i, j)]
        m = Correspondences(i, j, np.concatenate([x.uv_i for x in ms]), np.concatenate([x.uv_j for x in ms]),
                            np.concatenate([x.conf for x in ms]))
        idx, z_i, z_j = triangulate_pair(scene, m, config, rng)
        if len(idx) == 0:
            skipped.append((i, j, "no correspondence survived triangulation gating"))
            continue
        tri[(i, j)] = (m.uv_i[idx], m.uv_j[idx], z_i, z_j)
        for view, uv, z in ((i, m.uv_i[idx], z_i), (j, m.uv_j[idx], z_j)):
            zh = lookup_nearest(zhat.depth[view], uv).astype(np.float64)
            good = zh > 0
            num[view] += float(z[good].sum())
            den[view] += float(zh[good].sum())
            ratios[view].append(z[good] / zh[good])
    scales, counts = [], []
    for v in range(n):
        r = np.concatenate(ratios[v]) if ratios[v] else np.zeros(0)
        if len(r) < config.min_points_per_view:
            raise DegenerateError(f"view {v} ('{scene.views[v].name}'): only {len(r)} triangulated points "
                                  f"passed gating (need {config.min_points_per_view}); skipped pairs: {skipped}")
        counts.append(len(r))
        scales.append(float(np.median(r)) if config.estimator == "median" else num[v] / den[v])
    for s in skipped:
        log.warning("scale recovery skipped pair %s", s)
    return ScaleResult(tuple(scales), tuple(pairs), tuple(counts), tuple(skipped), tri)


# --------------------------------------------------------------------------- pose-alignment baseline
def umeyama_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama 1991). Returns (s, R, t)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    S, D = src - mu_s, dst - mu_d
    cov = D.T @ S / len(src)
    U, sig, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var_s = (S ** 2).sum() / len(src)
    if var_s <= 0:
        raise DegenerateError("similarity alignment: source points coincide")
    s = float(np.trace(np.diag(sig) @ E) / var_s)
    return s, R, mu_d - s * R @ mu_s


def pose_alignment_scales(scene: Scene, predictions: Sequence[PairPrediction], pair_log_offset: dict,
                          max_points: int = 2000) -> tuple[float, ...]:
    """Ablation baseline without scale recovery (paper: "w/o A").

    For view i, every pair (i, j) yields camera j's pose in camera i's frame by PnP on X_ij against image
    j's pixel grid; with the pair's aggregation offset applied these centres are in Z_hat_i's units. A
    similarity (Umeyama) aligning them, together with camera i's own centre, to the known centres in camera
    i's frame gives s_i as its scale factor.
    """
    rng = np.random.default_rng(0)
    scales = []
    for i, vi in enumerate(scene.views):
        est, known = [np.zeros(3)], [np.zeros(3)]
        for p in predictions:
            if p.i != i:
                continue
            vj = scene.views[p.j]
            H, W = p.hw
            uv = pixel_grid(H, W).reshape(-1, 2)
            X = p.X_ij.reshape(-1, 3).astype(np.float64) * np.exp(-pair_log_offset.get((p.i, p.j), 0.0))
            sel = rng.choice(len(uv), min(max_points, len(uv)), replace=False)
            ok, rvec, tvec, inl = cv2.solvePnPRansac(X[sel], uv[sel], vj.K, None, reprojectionError=3.0,
                                                   iterationsCount=200, flags=cv2.SOLVEPNP_SQPNP)
            if not ok or inl is None or len(inl) < 6:
                continue
            inl = inl.ravel()
            rvec, tvec = cv2.solvePnPRefineLM(X[sel][inl], uv[sel][inl], vj.K, None, rvec, tvec)
            R, _ = cv2.Rodrigues(rvec)
            est.append((-R.T @ tvec).ravel())  # camera j centre in camera i (pair units)
            known.append(transform(vi.T_cam_world, vj.center_world))
        if len(est) < 2:
            raise DegenerateError(f"view {i} ('{vi.name}'): no pair gave a PnP pose for the pose-alignment baseline")
        est, known = np.array(est), np.array(known)
        if len(est) == 2:  # two centres: the similarity's scale is the baseline-length ratio
            scales.append(float(np.linalg.norm(known[1]) / max(np.linalg.norm(est[1]), 1e-12)))
        else:
            scales.append(umeyama_similarity(est, known)[0])
    return tuple(scales)
