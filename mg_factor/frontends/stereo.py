"""Weight-free two-view front end: rectified semi-global stereo (OpenCV) on every view pair.

From RGB, known intrinsics and known (metric) poses alone it produces the records of the MASt3R front
end (``PairPrediction`` per ordered pair, dense ``Correspondences``), so the rest of the pipeline runs
unchanged on real captures without learned weights. Per unordered pair (a, b):

1. Geometry gate: viewing-direction angle, baseline relative to a nominal depth (where the optical
   axes pass closest, clipped to ``depth_range_m``), and predicted overlap. Pairs that plain rectified
   stereo cannot handle are dropped with a reason (``StereoResult.dropped``) and logged.
2. Rectification: ``cv2.stereoRectify`` gives the rectifying rotations (a vertical rectification is
   turned by 90 degrees so the baseline is always along x). The rectified cameras get one shared focal
   length (the larger of the two views', so no view loses resolution), shared rows (cy, cropped to the
   rows both images cover) and one canvas size, but each its own cx: the cx difference centres the
   searched disparities on 0 and the canvas is padded by the largest |disparity| on both sides (SGBM
   leaves those border columns unmatched). A rectification that would magnify parts of an image very
   unevenly or need a huge canvas is dropped ("too distorting").
3. ``cv2.StereoSGBM`` in both directions (the right-to-left run on mirrored images), left-right check.
4. Back to the original pixel grids: each original pixel's ray is mapped into the rectified image
   (``cv2.undistortPoints`` with R, P), the disparity is read there (bilinear only when the 4 neighbours
   are valid and agree, else nearest, so nothing is interpolated across a depth edge), and the depth is
   the z of the ray at the triangulated rectified depth ``Z = f B / (d - (cx_L - cx_R))``.

5. Correspondences (``StereoConfig.matcher``), on a ``match_stride_px`` grid of each image with a per-pair
   budget: by default from DIS optical flow on the rectified pair (forward-backward and epipolar checked),
   i.e. from a matcher independent of the SGBM depth, so the refinement's triangulation is new evidence
   (matches derived from the SGBM depth would triangulate to that depth: s = 1 and nothing to refine).
   Dropped (too wide) pairs can optionally still contribute guided SIFT matches (``wide_pair_matches``).

Pixel conventions: OpenCV throughout (pixel centres at integers), as in :mod:`mg_factor.types`; the
maps of ``initUndistortRectifyMap``/``remap`` and the SGBM disparities use the same convention.

Confidences mimic MASt3R's scale (>= 1, larger = better): ``C = 1 + (conf_max - 1) * q`` with
``q = lr_term * texture_term`` in [0, 1], ``lr_term = 1 - |d_L - d_R| / lr_max_diff_px`` and
``texture_term = min(1, local grey std / texture_ref)``. Pixels without a consistent disparity get
``C = Q = 0`` and a hole-filled placeholder depth (a pointmap must have z > 0 everywhere). ``Q = C``
(no descriptors; ``D`` is None). Because poses are metric, the stereo depth is metric already and
triangulation-based scale recovery should find s ~ 1.
"""
from __future__ import annotations

import itertools
import logging
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import cv2
import numpy as np
from scipy import ndimage

from mg_factor.errors import DegenerateError, InputError
from mg_factor.geometry import fundamental_from_poses
from mg_factor.types import Correspondences, PairPrediction, Scene, View, backproject, pixel_grid, project, \
    sample_bilinear, transform

log = logging.getLogger(__name__)

_DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


@dataclass(frozen=True)
class StereoConfig:
    """Rectified SGBM stereo front end."""

    depth_range_m: tuple[float, float] = (0.15, 2.0)
    """Depths searched by SGBM, metres (default 0.15-2.0: tabletop captures); sets the disparity range."""
    max_view_angle_deg: float = 50.0
    """Pairs whose optical axes differ by more are dropped (degrees; default 50). Measured on the real
    captures: pairs up to ~43 deg keep a 4-10 mm median error, at 55-57 deg some pairs fail (> 4 cm)."""
    min_baseline_ratio: float = 0.02
    """Pairs with baseline / nominal depth below this are dropped: disparities too small (default 0.02)."""
    max_baseline_ratio: float = 1.0
    """Pairs with baseline / nominal depth above this are dropped: too wide for block matching (default 1.0;
    converging pairs reach it near 60 deg, so the view angle usually decides)."""
    min_overlap: float = 0.2
    """Pairs where less than this share of one view's pixels (rays at the nominal depth) land in the other
    are dropped (default 0.2)."""
    max_canvas_ratio: float = 10.0
    """Drop a pair whose rectified canvas would exceed this many times the original pixel count (default 10)."""
    max_magnification_ratio: float = 10.0
    """Drop a pair whose rectifying homography magnifies one part of an image more than this many times
    another part (default 10)."""
    max_disparities: int = 320
    """Largest SGBM disparity search range, pixels (multiple of 16; default 320). When the depth range needs
    more, the window is centred on the nominal depth."""
    block_size: int = 5
    """SGBM block size, pixels (odd; default 5)."""
    p1: int = 8
    """SGBM smoothness penalty P1 per channel and block pixel (P1 = p1 * 3 * block_size^2; default 8)."""
    p2: int = 32
    """SGBM smoothness penalty P2 per channel and block pixel (default 32)."""
    uniqueness_ratio: int = 10
    """SGBM uniqueness margin, percent (default 10)."""
    speckle_window: int = 100
    """SGBM speckle filter: largest speckle region removed, pixels (default 100; 0 disables)."""
    speckle_range: int = 2
    """SGBM speckle filter: disparity variation within one region, pixels (default 2)."""
    lr_max_diff_px: float = 1.0
    """Left-right check: largest |d_L - d_R| of a kept pixel, pixels (default 1.0)."""
    texture_ref: float = 6.0
    """Local grey-level std (0-255 scale) at which texture confidence saturates (default 6)."""
    texture_window_px: int = 7
    """Window of the local grey-level std, pixels (default 7)."""
    conf_max: float = 10.0
    """C (and Q) of a perfectly consistent, well-textured pixel; C ranges over [1, conf_max] (default 10)."""
    min_valid_fraction: float = 0.02
    """Drop a pair where fewer than this share of either view's pixels pass the left-right check (default 0.02)."""
    edge_band_px: int = 0
    """Drop pixels within this distance of a disparity jump (> edge_jump_px), pixels (default 0 = off)."""
    edge_jump_px: float = 3.0
    """Disparity difference that counts as a depth edge for ``edge_band_px``, pixels (default 3)."""
    matcher: str = "flow"
    """Where the correspondences come from. 'flow' (default): dense DIS optical flow (OpenCV) on the rectified
    pair, both directions, forward-backward and epipolar checked -- a matcher independent of the SGBM depth,
    so triangulating its matches is new evidence the refinement can use. 'disparity': the SGBM depth itself
    reprojected into the other view (triangulation then returns that depth: s = 1 and refinement only
    enforces consistency between pairs)."""
    match_stride_px: int = 2
    """Stride of the correspondence grid in image i, pixels (default 2). Measured on tabletop_box, 5 views at
    512x384: 124k flow matches (a 1 px grid of SGBM-derived matches gave ~1M and 160 s of refinement), refined
    in ~1 s; a 4 px grid (the simulator's) gives 31k but a 4x sparser fused cloud."""
    max_matches_per_pair: int = 20000
    """Correspondence budget per ordered pair: a seeded random subset when the grid yields more (default
    20000; 0 = no cap)."""
    flow_preset: str = "medium"
    """DIS optical flow preset: 'ultrafast', 'fast' or 'medium' (default 'medium')."""
    flow_finest_scale: int = 0
    """DIS finest pyramid level (0 = full resolution; the 'medium' preset's own is 1). Default 0: measured on
    tabletop_box, 2-view depth of the flow matches 4.8 mm median vs 5.1 mm at level 1, for ~2x the time."""
    flow_refine_iterations: int = 10
    """DIS variational refinement iterations per level (preset 'medium' uses 5; default 10)."""
    flow_fb_max_px: float = 1.0
    """'flow' matcher: largest forward-backward error |f(x) + b(x + f(x))| of a kept match, pixels (default 1)."""
    flow_epipolar_max_px: float = 1.0
    """'flow' matcher: largest vertical (off-epipolar-line) flow on the rectified pair, pixels (default 1)."""
    wide_pair_matches: bool = False
    """For pairs dropped by the geometry gates (too wide / distorting for rectified stereo) still match SIFT
    features guided by the known epipolar geometry; they give correspondences but no depth prediction.
    Default False: measured on the GraspNet sample's 57-degree pairs (views 16/135, 512 px) it finds only
    37-68 matches per pair, of which 26-58 % are within 1 cm of the sensor depth, too few and too wrong to
    help refinement (the 8 cm RealSense/Kinect pairs of one view id reach 70 %)."""
    sift_features: int = 4000
    """SIFT keypoints per image for wide pairs (default 4000)."""
    sift_ratio: float = 0.8
    """Lowe ratio test threshold for wide-pair SIFT matches (default 0.8)."""
    sift_epipolar_max_px: float = 1.5
    """Wide-pair SIFT matches farther than this from the known epipolar line (in both images) are dropped,
    pixels (default 1.5)."""

    def __post_init__(self):
        if self.matcher not in ("flow", "disparity"):
            raise InputError(f"StereoConfig: field 'matcher' is {self.matcher!r}, expected 'flow' or 'disparity'")
        if self.flow_preset not in _DIS_PRESETS:
            raise InputError(f"StereoConfig: field 'flow_preset' is {self.flow_preset!r}, expected one of "
                             f"{sorted(_DIS_PRESETS)}")
        if self.match_stride_px < 1 or self.max_matches_per_pair < 0:
            raise InputError("StereoConfig: 'match_stride_px' must be >= 1 and 'max_matches_per_pair' >= 0")


@dataclass(frozen=True)
class PairGeometry:
    """Rectification of the unordered pair (a, b); 'L'/'R' are SGBM's left/right images.

    R_rect_cam: {view index: 3x3 rotation camera -> rectified frame}; P: {view: 3x3 rectified K};
    baseline_m: |baseline|; left, right: view indices; canvas_hw: rectified image size;
    disp_min, num_disp: SGBM disparity range; nominal_depth_m: the depth used by the gates.
    """

    a: int
    b: int
    left: int
    right: int
    R_rect_cam: dict
    P: dict
    baseline_m: float
    canvas_hw: tuple[int, int]
    disp_min: int
    num_disp: int
    nominal_depth_m: float
    view_angle_deg: float

    @property
    def f(self) -> float:
        return float(self.P[self.left][0, 0])

    @property
    def disp_offset(self) -> float:
        """cx_L - cx_R: the disparity of a point at infinite depth."""
        return float(self.P[self.left][0, 2] - self.P[self.right][0, 2])


@dataclass
class StereoResult:
    """Output of :func:`stereo_predictions`.

    predictions: PairPrediction per ordered pair of every kept unordered pair.
    correspondences: Correspondences per ordered pair (pixels of i with a consistent disparity).
    dropped: [(i, j, reason)] unordered pairs (i < j) without a stereo depth prediction; with
        ``wide_pair_matches`` their SIFT correspondences are still in ``correspondences``.
    diagnostics: {(i, j): dict} per kept pair (valid fractions, disparity range, canvas, seconds).
    """

    predictions: list = field(default_factory=list)
    correspondences: list = field(default_factory=list)
    dropped: list = field(default_factory=list)
    diagnostics: dict = field(default_factory=dict)
    wide_pairs: dict = field(default_factory=dict)
    """{(i, j): {'n_matches', 'seconds'} or {'reason'}}: SIFT matching of the dropped pairs (wide_pair_matches)."""

    def views_without_pairs(self, n_views: int) -> list[int]:
        have = {p.i for p in self.predictions}
        return [k for k in range(n_views) if k not in have]


# --------------------------------------------------------------------------- geometry
def _focal(K: np.ndarray) -> float:
    return float(np.sqrt(K[0, 0] * K[1, 1]))


def _border_pixels(hw: tuple[int, int], n: int = 16) -> np.ndarray:
    H, W = hw
    us, vs = np.linspace(0, W - 1, n), np.linspace(0, H - 1, n)
    pts = [(u, 0) for u in us] + [(u, H - 1) for u in us] + [(0, v) for v in vs] + [(W - 1, v) for v in vs]
    return np.array(pts + [((W - 1) / 2, (H - 1) / 2)], dtype=np.float64)


def nominal_depth(va: View, vb: View, depth_range_m: tuple[float, float]) -> float:
    """Depth along the optical axes where they pass closest (clipped to the range); the range's
    geometric mean when the axes are near parallel or diverge."""
    ca, cb = va.center_world, vb.center_world
    za, zb = va.T_world_cam[:3, 2], vb.T_world_cam[:3, 2]
    lo, hi = depth_range_m
    A = np.array([[za @ za, -za @ zb], [za @ zb, -zb @ zb]])
    if abs(np.linalg.det(A)) < 1e-3:  # axes within ~2 degrees of parallel
        return float(np.sqrt(lo * hi))
    s, t = np.linalg.solve(A, np.array([(cb - ca) @ za, (cb - ca) @ zb]))
    if s <= 0 or t <= 0:
        return float(np.sqrt(lo * hi))
    return float(np.clip(0.5 * (s + t), lo, hi))


def overlap_fraction(va: View, vb: View, depth_m: float, n: int = 24) -> float:
    """Share of a grid of va's pixels whose rays, at ``depth_m``, project inside vb in front of it."""
    H, W = va.hw
    v, u = np.meshgrid(np.linspace(0, H - 1, n), np.linspace(0, W - 1, n), indexing="ij")
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    p = transform(vb.T_cam_world @ va.T_world_cam, backproject(uv, np.full(len(uv), depth_m), va.K))
    uvb, z = project(p, vb.K)
    Hb, Wb = vb.hw
    ok = (z > 0) & (uvb[:, 0] >= -0.5) & (uvb[:, 0] <= Wb - 0.5) & (uvb[:, 1] >= -0.5) & (uvb[:, 1] <= Hb - 0.5)
    return float(ok.mean())


def rectify_pair(scene: Scene, a: int, b: int, config: StereoConfig = StereoConfig()):
    """PairGeometry of (a, b), or a string saying why plain rectified stereo cannot handle the pair."""
    va, vb = scene.views[a], scene.views[b]
    H, W = va.hw
    T_b_a = vb.T_cam_world @ va.T_world_cam
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    B = float(np.linalg.norm(t))
    angle = float(np.degrees(np.arccos(np.clip(va.T_world_cam[:3, 2] @ vb.T_world_cam[:3, 2], -1, 1))))
    z_nom = nominal_depth(va, vb, config.depth_range_m)
    if angle > config.max_view_angle_deg:
        return f"viewing directions differ by {angle:.0f} deg (> max_view_angle_deg {config.max_view_angle_deg:g}): too wide for rectified stereo"
    if B / z_nom < config.min_baseline_ratio:
        return f"baseline {B * 1000:.0f} mm is {B / z_nom:.3f} of the nominal depth {z_nom:.2f} m (< min_baseline_ratio {config.min_baseline_ratio:g}): too small"
    if B / z_nom > config.max_baseline_ratio:
        return f"baseline {B * 1000:.0f} mm is {B / z_nom:.2f} of the nominal depth {z_nom:.2f} m (> max_baseline_ratio {config.max_baseline_ratio:g}): too wide"
    ov = min(overlap_fraction(va, vb, z_nom), overlap_fraction(vb, va, z_nom))
    if ov < config.min_overlap:
        return f"only {ov:.0%} of the views overlap at the nominal depth {z_nom:.2f} m (< min_overlap {config.min_overlap:g})"

    zero = np.zeros(5)
    R1, R2, *_ = cv2.stereoRectify(va.K, zero, vb.K, zero, (W, H), np.ascontiguousarray(R), t.reshape(3, 1).copy(),
                                 flags=cv2.CALIB_ZERO_DISPARITY)
    c_b_in_a = -R.T @ t
    if abs((R1 @ c_b_in_a)[1]) > abs((R1 @ c_b_in_a)[0]):  # vertical rectification: turn baseline onto x
        R1 = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ R1
    R2 = R1 @ R.T  # both rectified frames share one orientation
    bx = float((R1 @ c_b_in_a)[0])
    rot = {a: R1, b: R2}
    f = max(_focal(va.K), _focal(vb.K))
    # Rectified pixel coordinates (with cx = cy = 0) of each image's border, and magnification spread.
    xs, ys = {}, {}
    for k, v in ((a, va), (b, vb)):
        Hk = np.diag([f, f, 1.0]) @ rot[k] @ np.linalg.inv(v.K)
        p = np.c_[_border_pixels(v.hw), np.ones(len(_border_pixels(v.hw)))] @ Hk.T
        if np.any(p[:, 2] <= 1e-6 * np.abs(p[:, :2]).max()):
            return "rectification too distorting: part of an image maps behind the rectified plane"
        # |det| of the Jacobian of x -> Hk x at each pixel is det(Hk) / w^3 (w = third coordinate).
        mag = np.abs(np.linalg.det(Hk)) ** 0.5 / np.abs(p[:, 2]) ** 1.5
        if mag.max() / mag.min() > config.max_magnification_ratio:
            return (f"rectification too distorting: magnification varies {mag.max() / mag.min():.1f}x over "
                    f"view {k} (> max_magnification_ratio {config.max_magnification_ratio:g})")
        xs[k], ys[k] = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    # Rows only where both images have content (nothing else can be matched); full width of each image.
    y0 = max(ys[a].min(), ys[b].min())
    y1 = min(ys[a].max(), ys[b].max())
    if y1 - y0 < 0.2 * H:
        return f"only {max(y1 - y0, 0) / H:.0%} of the image height is shared by the rectified views: too little overlap"
    Hr = int(np.ceil(y1 - y0)) + 1
    left, right = (a, b) if bx > 0 else (b, a)
    # Disparity d = x_L - x_R = f B / Z + (cx_L - cx_R). Choose cx_L - cx_R so that the searched depth
    # range maps to disparities centred on 0, then pad the canvas on both sides by the largest |d|:
    # SGBM leaves columns x < max(d) and x >= W + min(d) unmatched, so content must sit inside the pad.
    lo, hi = config.depth_range_m
    fb = f * abs(bx)
    d_far, d_near = fb / hi, fb / lo
    span = min(d_near - d_far, config.max_disparities - 16.0)
    # A capped window is centred on the nominal depth (and kept inside the configured depth range).
    d_mid = float(np.clip(fb / z_nom, d_far + 0.5 * span, d_near - 0.5 * span))
    offset = -d_mid
    disp_min = int(np.floor(-0.5 * span))
    num = max(16, int(np.ceil((span + 2) / 16.0)) * 16)
    pad = max(abs(disp_min), abs(disp_min + num)) + 1
    x0 = min(xs[left].min(), xs[right].min() - offset)
    x1 = max(xs[left].max(), xs[right].max() - offset)
    if (x1 - x0) * Hr > config.max_canvas_ratio * H * W:
        return (f"rectification too distorting: rectified canvas {x1 - x0:.0f}x{Hr} exceeds max_canvas_ratio "
                f"{config.max_canvas_ratio:g} x the {W}x{H} images")
    cx = {left: pad - x0, right: pad - x0 - offset}  # offset = cx_L - cx_R
    Wr = int(np.ceil(x1 - x0)) + 1 + 2 * pad
    P = {k: np.array([[f, 0.0, cx[k]], [0.0, f, -y0], [0.0, 0.0, 1.0]]) for k in (a, b)}
    return PairGeometry(a, b, left, right, rot, P, abs(bx), (Hr, Wr), disp_min, num, z_nom, angle)


# --------------------------------------------------------------------------- disparity
def _grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def texture_strength(rgb: np.ndarray, window_px: int) -> np.ndarray:
    """Local standard deviation of the grey image (0-255 scale) in a window_px box."""
    g = _grey(rgb).astype(np.float32)
    m = cv2.boxFilter(g, -1, (window_px, window_px), borderType=cv2.BORDER_REFLECT)
    m2 = cv2.boxFilter(g * g, -1, (window_px, window_px), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(m2 - m * m, 0.0))


def _sgbm(config: StereoConfig, disp_min: int, num: int):
    bs = config.block_size
    return cv2.StereoSGBM_create(minDisparity=disp_min, numDisparities=num, blockSize=bs,
                                 P1=config.p1 * 3 * bs * bs, P2=config.p2 * 3 * bs * bs, disp12MaxDiff=-1,
                                 uniquenessRatio=config.uniqueness_ratio, speckleWindowSize=config.speckle_window,
                                 speckleRange=config.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def rectify_images(scene: Scene, g: PairGeometry):
    """({view: rectified RGB on the canvas}, {view: canvas pixels that come from inside the image})."""
    Hr, Wr = g.canvas_hw
    rect, valid = {}, {}
    for k in (g.left, g.right):
        v = scene.views[k]
        m1, m2 = cv2.initUndistortRectifyMap(v.K, None, g.R_rect_cam[k], g.P[k], (Wr, Hr), cv2.CV_32FC1)
        rect[k] = cv2.remap(v.rgb, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        valid[k] = (m1 >= 0) & (m1 <= v.hw[1] - 1) & (m2 >= 0) & (m2 <= v.hw[0] - 1)
    return rect, valid


def rectified_disparities(scene: Scene, g: PairGeometry, config: StereoConfig, rectified=None):
    """SGBM both ways on the rectified pair (``rectified``: the output of :func:`rectify_images`, or None).

    Returns {view: (disparity on its rectified grid, NaN = none, |d_L - d_R| there)}; disparity is
    always d = x_L - x_R (positive), for the left image at x_L and for the right image at x_R.
    """
    Hr, Wr = g.canvas_hw
    rect, valid = rectify_images(scene, g) if rectified is None else rectified
    sgbm = _sgbm(config, g.disp_min, g.num_disp)
    dL = sgbm.compute(rect[g.left], rect[g.right]).astype(np.float32) / 16.0
    dR = sgbm.compute(rect[g.right][:, ::-1].copy(), rect[g.left][:, ::-1].copy())[:, ::-1].astype(np.float32) / 16.0
    bad = g.disp_min - 0.5
    dL[(dL < bad) | ~valid[g.left]] = np.nan
    dR[(dR < bad) | ~valid[g.right]] = np.nan
    cols = np.arange(Wr)[None, :].repeat(Hr, 0)
    rows = np.arange(Hr)[:, None].repeat(Wr, 1)

    def lr(d_src, d_other, sign):
        # The other image's disparity at the matched column (x_R = x_L - d, x_L = x_R + d).
        with np.errstate(invalid="ignore"):
            x = np.rint(cols + sign * np.nan_to_num(d_src, nan=-1e6)).astype(np.int64)
        ok = np.isfinite(d_src) & (x >= 0) & (x < Wr)
        err = np.full(d_src.shape, np.inf, np.float32)
        err[ok] = np.abs(d_src[ok] - d_other[rows[ok], x[ok]])
        err[~np.isfinite(err)] = np.inf
        return err

    eL, eR = lr(dL, dR, -1.0), lr(dR, dL, +1.0)
    for d, e in ((dL, eL), (dR, eR)):
        d[~(e <= config.lr_max_diff_px)] = np.nan
        if config.edge_band_px > 0:
            # Block matching fattens foreground across depth edges: drop a band around disparity jumps.
            k = np.ones((2 * config.edge_band_px + 1,) * 2, np.uint8)
            hi = cv2.dilate(np.nan_to_num(d, nan=-1e4), k)
            lo = -cv2.dilate(-np.nan_to_num(d, nan=1e4), k)
            jump = (hi - lo > config.edge_jump_px) & (hi > -1e3) & (lo < 1e3)
            d[jump] = np.nan
    return {g.left: (dL, eL), g.right: (dR, eR)}


def _sample_edge_aware(d: np.ndarray, e: np.ndarray, xy: np.ndarray):
    """Disparity (NaN = none) and LR error at float rectified pixels: bilinear when the 4 neighbours are
    valid and within 1 px of each other, else the nearest pixel."""
    Hr, Wr = d.shape
    x, y = xy[..., 0], xy[..., 1]
    xi, yi = np.rint(x).astype(np.int64), np.rint(y).astype(np.int64)
    inb = (xi >= 0) & (xi < Wr) & (yi >= 0) & (yi < Hr)
    out = np.full(x.shape, np.nan, np.float32)
    err = np.full(x.shape, np.inf, np.float32)
    out[inb] = d[yi[inb], xi[inb]]
    err[inb] = e[yi[inb], xi[inb]]
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    in4 = (x0 >= 0) & (x0 + 1 < Wr) & (y0 >= 0) & (y0 + 1 < Hr)
    idx = np.flatnonzero(in4)
    X0, Y0 = x0.ravel()[idx], y0.ravel()[idx]
    q = np.stack([d[Y0, X0], d[Y0, X0 + 1], d[Y0 + 1, X0], d[Y0 + 1, X0 + 1]])
    with np.errstate(invalid="ignore"):
        smooth = np.all(np.isfinite(q), axis=0) & (q.max(axis=0) - q.min(axis=0) <= 1.0)
    fx, fy = x.ravel()[idx] - X0, y.ravel()[idx] - Y0
    bil = (1 - fx) * (1 - fy) * q[0] + fx * (1 - fy) * q[1] + (1 - fx) * fy * q[2] + fx * fy * q[3]
    flat = out.ravel()
    flat[idx[smooth]] = bil[smooth]
    return flat.reshape(x.shape), err


def depth_on_original_grid(view: View, k: int, g: PairGeometry, disp: np.ndarray, err: np.ndarray):
    """Depth (NaN = none) and LR error on view k's own pixel grid from its rectified disparity."""
    H, W = view.hw
    uv = pixel_grid(H, W).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(uv, view.K, None, R=g.R_rect_cam[k], P=g.P[k]).reshape(H, W, 2)
    d, e = _sample_edge_aware(disp, err, xy)
    P = g.P[k]
    with np.errstate(invalid="ignore", divide="ignore"):
        Zr = g.f * g.baseline_m / (d - g.disp_offset)
    Zr[~(Zr > 0)] = np.nan
    ray = np.stack([(xy[..., 0] - P[0, 2]) / P[0, 0], (xy[..., 1] - P[1, 2]) / P[1, 1], np.ones((H, W))], -1)
    z_cam = (ray @ g.R_rect_cam[k])[..., 2] * Zr  # z of R^T (Zr * ray)
    z_cam[~(z_cam > 0)] = np.nan
    return z_cam.astype(np.float32), e


def _fill_holes(z: np.ndarray) -> np.ndarray:
    """Placeholder depth for pixels without an estimate: the nearest valid pixel's depth."""
    bad = ~np.isfinite(z)
    if not bad.any():
        return z
    _, (ri, ci) = ndimage.distance_transform_edt(bad, return_indices=True)
    return z[ri, ci]


# --------------------------------------------------------------------------- correspondences
def _budget(uv_i: np.ndarray, uv_j: np.ndarray, conf: np.ndarray, i: int, j: int, cap: int):
    """At most ``cap`` matches (0 = all): a random subset seeded by the pair, in grid order."""
    if cap <= 0 or len(conf) <= cap:
        return uv_i, uv_j, conf
    keep = np.sort(np.random.default_rng([i, j]).choice(len(conf), cap, replace=False))
    return uv_i[keep], uv_j[keep], conf[keep]


def _grid(hw: tuple[int, int], stride: int) -> np.ndarray:
    v, u = np.mgrid[0:hw[0]:stride, 0:hw[1]:stride]
    return np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)


def _nearest_value(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    H, W = img.shape[:2]
    return img[np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1), np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1)]


def _disparity_matches(scene: Scene, i: int, j: int, z_i: np.ndarray, Q_i: np.ndarray, Q_j: np.ndarray,
                       valid_i: np.ndarray, config: StereoConfig) -> Correspondences:
    """matcher='disparity': grid pixels of i reprojected into j through the SGBM depth of i."""
    vi, vj = scene.views[i], scene.views[j]
    uv_i = _grid(vi.hw, config.match_stride_px)
    uv_i = uv_i[_nearest_value(valid_i, uv_i)]
    vv, uu = uv_i[:, 1].astype(int), uv_i[:, 0].astype(int)
    p_j = transform(vj.T_cam_world @ vi.T_world_cam, backproject(uv_i, z_i[vv, uu].astype(np.float64), vi.K))
    uv_j, zj = project(p_j, vj.K)
    Hj, Wj = vj.hw
    ok = (zj > 0) & (uv_j[:, 0] >= 0) & (uv_j[:, 0] <= Wj - 1) & (uv_j[:, 1] >= 0) & (uv_j[:, 1] <= Hj - 1)
    uv_i, uv_j, vv, uu = uv_i[ok], uv_j[ok], vv[ok], uu[ok]
    conf = np.sqrt(Q_i[vv, uu] * _nearest_value(Q_j, uv_j))
    return Correspondences(i, j, *_budget(uv_i, uv_j, conf, i, j, config.max_matches_per_pair))


def _shift_x(img: np.ndarray, dx: float) -> np.ndarray:
    """out(x, y) = img(x + dx, y) (linear, zero outside)."""
    M = np.array([[1.0, 0.0, dx], [0.0, 1.0, 0.0]])  # with WARP_INVERSE_MAP: source = M @ destination
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT)


def rectified_flow(rect: dict, g: PairGeometry, config: StereoConfig) -> dict:
    """{view k: DIS optical flow (Hr x Wr x 2, canvas pixels) from k's rectified image to the other's}.

    DIS is coarse to fine and loses displacements beyond a few pyramid levels' reach, so the right image is
    first shifted by the dominant horizontal displacement between the two rectified images (phase
    correlation of the images themselves, not the SGBM result) and the shift is added back to the flow."""
    dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[config.flow_preset])
    dis.setFinestScale(config.flow_finest_scale)
    dis.setVariationalRefinementIterations(config.flow_refine_iterations)
    gl, gr = _grey(rect[g.left]), _grey(rect[g.right])
    win = cv2.createHanningWindow((gl.shape[1], gl.shape[0]), cv2.CV_32F)
    (dx, _), _ = cv2.phaseCorrelate(gl.astype(np.float32), gr.astype(np.float32), win)
    dx = float(np.clip(dx, -0.5 * gl.shape[1], 0.5 * gl.shape[1]))
    gr_s = _shift_x(gr, dx)  # gr_s(x) = gr(x + dx): a point at x_R sits at x_R - dx
    f_lr = dis.calc(gl, gr_s, None)
    f_lr[..., 0] += dx
    f_rl_s = dis.calc(gr_s, gl, None)  # on gr_s's grid: x_L = (x_R - dx) + f(x_R - dx)
    f_rl = _shift_x(f_rl_s, -dx)  # value at x_R of f_rl_s(x_R - dx)
    f_rl[..., 0] -= dx
    return {g.left: f_lr, g.right: f_rl}


def _rect_to_pixels(view: View, k: int, g: PairGeometry, xy: np.ndarray):
    """Rectified canvas pixels (N x 2) of view k -> (its original pixels N x 2, in front of the camera)."""
    P = g.P[k]
    ray = np.stack([(xy[:, 0] - P[0, 2]) / P[0, 0], (xy[:, 1] - P[1, 2]) / P[1, 1], np.ones(len(xy))], -1)
    uv, z = project(ray @ g.R_rect_cam[k], view.K)  # R^T ray: camera frame
    return uv, z > 0


def _flow_matches(scene: Scene, i: int, j: int, g: PairGeometry, flow: dict, valid: dict, tex: dict,
                  config: StereoConfig) -> Correspondences:
    """matcher='flow': grid pixels of i, moved by the rectified flow i -> j, snapped onto the epipolar line
    (the rectified row of i). Kept when forward-backward consistent, nearly on the epipolar line, inside
    both images, and with a disparity in the searched depth range. Q = 1 + (conf_max - 1) * q with
    q = (1 - fb / flow_fb_max_px) * sqrt(texture_i * texture_j), the SGBM confidences' scale."""
    vi, vj = scene.views[i], scene.views[j]
    Hr, Wr = g.canvas_hw
    uv_i = _grid(vi.hw, config.match_stride_px)
    xy_i = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), vi.K, None, R=g.R_rect_cam[i], P=g.P[i]).reshape(-1, 2)
    inside = (xy_i[:, 0] >= 0) & (xy_i[:, 0] <= Wr - 1) & (xy_i[:, 1] >= 0) & (xy_i[:, 1] <= Hr - 1)
    uv_i, xy_i = uv_i[inside], xy_i[inside]
    f = sample_bilinear(flow[i], xy_i)
    xy_j = xy_i + f
    b = sample_bilinear(flow[j], xy_j)
    fb = np.linalg.norm(f + b, axis=1)
    d = (xy_i[:, 0] - xy_j[:, 0]) if i == g.left else (xy_j[:, 0] - xy_i[:, 0])  # d = x_L - x_R
    xy_j = np.stack([xy_j[:, 0], xy_i[:, 1]], -1)  # on the epipolar line
    ok = ((fb <= config.flow_fb_max_px) & (np.abs(f[:, 1]) <= config.flow_epipolar_max_px)
          & (d >= g.disp_min) & (d <= g.disp_min + g.num_disp)
          & (xy_j[:, 0] >= 0) & (xy_j[:, 0] <= Wr - 1))
    ok[ok] &= _nearest_value(valid[i], xy_i[ok]) & _nearest_value(valid[j], xy_j[ok])
    uv_j, front = _rect_to_pixels(vj, j, g, xy_j)
    Hj, Wj = vj.hw
    ok &= front & (uv_j[:, 0] >= 0) & (uv_j[:, 0] <= Wj - 1) & (uv_j[:, 1] >= 0) & (uv_j[:, 1] <= Hj - 1)
    uv_i, uv_j, fb = uv_i[ok], uv_j[ok], fb[ok]
    q = (1.0 - fb / config.flow_fb_max_px) * np.sqrt(_nearest_value(tex[i], uv_i) * _nearest_value(tex[j], uv_j))
    conf = 1.0 + (config.conf_max - 1.0) * np.clip(q, 0.0, 1.0)
    return Correspondences(i, j, *_budget(uv_i, uv_j, conf, i, j, config.max_matches_per_pair))


def flow_correspondences(scene: Scene, a: int, b: int, config: StereoConfig = StereoConfig()):
    """Both ordered DIS-flow correspondences of the unordered pair (a, b) on the rectified pair, without SGBM
    (``matcher='flow'``'s matches alone), or the reason (str) the pair cannot be rectified. Used by the
    multi-view stereo front end for matches independent of its depth."""
    g = rectify_pair(scene, a, b, config)
    if isinstance(g, str):
        return g
    rectified, valid = rectify_images(scene, g)
    flow = rectified_flow(rectified, g, config)
    tex = {k: _texture_term(scene.views[k], config) for k in (a, b)}
    return tuple(_flow_matches(scene, i, j, g, flow, valid, tex, config) for i, j in ((a, b), (b, a)))


def _texture_term(view: View, config: StereoConfig) -> np.ndarray:
    return np.clip(texture_strength(view.rgb, config.texture_window_px) / config.texture_ref, 0.0, 1.0)


# --------------------------------------------------------------------------- wide pairs (no stereo)
def sift_features(rgb: np.ndarray, n_features: int):
    """OpenCV SIFT on an RGB image: keypoint pixels (N x 2, float64) and descriptors (N x 128)."""
    kp, desc = cv2.SIFT_create(nfeatures=n_features).detectAndCompute(_grey(rgb), None)
    pts = np.array([k.pt for k in kp], np.float64).reshape(-1, 2)
    return pts, desc if desc is not None else np.zeros((0, 128), np.float32)


def _sift(view: View, config: StereoConfig, cache: dict):
    if view.name not in cache:
        cache[view.name] = sift_features(view.rgb, config.sift_features)
    return cache[view.name]


def _triangulated_depths(va: View, vb: View, uv_a: np.ndarray, uv_b: np.ndarray):
    """Midpoint triangulation with the known poses: z-depth of each match in camera a and camera b."""
    ra = backproject(uv_a, np.ones(len(uv_a)), va.K) @ va.T_world_cam[:3, :3].T  # world directions, z_cam = 1
    rb = backproject(uv_b, np.ones(len(uv_b)), vb.K) @ vb.T_world_cam[:3, :3].T
    ca, cb = va.center_world, vb.center_world
    # Solve [ra, -rb] [sa, sb]^T ~ cb - ca per match (rays scaled to z = 1, so s is the z-depth).
    A = np.stack([ra, -rb], -1)  # N x 3 x 2
    AtA = np.einsum("nki,nkj->nij", A, A)
    Atb = np.einsum("nki,k->ni", A, cb - ca)
    det = AtA[:, 0, 0] * AtA[:, 1, 1] - AtA[:, 0, 1] ** 2
    det = np.where(np.abs(det) < 1e-12, np.nan, det)
    sa = (AtA[:, 1, 1] * Atb[:, 0] - AtA[:, 0, 1] * Atb[:, 1]) / det
    sb = (AtA[:, 0, 0] * Atb[:, 1] - AtA[:, 0, 1] * Atb[:, 0]) / det
    return sa, sb


def wide_pair_matches(scene: Scene, a: int, b: int, config: StereoConfig = StereoConfig(),
                      cache: Optional[dict] = None):
    """Guided SIFT matches of a pair too wide for rectified stereo.

    Every feature of a is matched only against the features of b within ``sift_epipolar_max_px`` of its
    known epipolar line (and vice versa; mutual best), with Lowe's ratio test among those candidates, and
    kept when it triangulates inside ``depth_range_m`` in both cameras.
    Q = 1 + (conf_max - 1) * (1 - (ratio / sift_ratio)^2). Returns Correspondences or a reason (str)."""
    cache = {} if cache is None else cache
    va, vb = scene.views[a], scene.views[b]
    pa, da = _sift(va, config, cache)
    pb, db = _sift(vb, config, cache)
    if len(pa) < 2 or len(pb) < 2:
        return f"too few SIFT features ({len(pa)}, {len(pb)})"
    F = fundamental_from_poses(va.K, va.T_world_cam, vb.K, vb.T_world_cam)
    la = np.c_[pa, np.ones(len(pa))] @ F.T  # epipolar lines in b of a's features
    lb = np.c_[pb, np.ones(len(pb))] @ F    # epipolar lines in a of b's features
    xa, xb = np.c_[pa, np.ones(len(pa))], np.c_[pb, np.ones(len(pb))]
    e_in_b = np.abs(la @ xb.T) / np.linalg.norm(la[:, :2], axis=1)[:, None]
    e_in_a = np.abs(xa @ lb.T) / np.linalg.norm(lb[:, :2], axis=1)[None, :]
    allowed = (e_in_b <= config.sift_epipolar_max_px) & (e_in_a <= config.sift_epipolar_max_px)
    da64, db64 = da.astype(np.float64), db.astype(np.float64)
    D2 = (da64 ** 2).sum(1)[:, None] + (db64 ** 2).sum(1)[None, :] - 2.0 * da64 @ db64.T
    D = np.where(allowed, np.sqrt(np.maximum(D2, 0.0)), np.inf)
    best_b = np.argmin(D, 1)
    best_a = np.argmin(D, 0)
    part = np.partition(D, 1, axis=1)[:, :2] if D.shape[1] >= 2 else np.c_[D, np.full(len(D), np.inf)]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = part[:, 0] / part[:, 1]
    ia = np.flatnonzero(np.isfinite(part[:, 0]) & (np.nan_to_num(ratio, nan=1.0) < config.sift_ratio)
                        & (best_a[best_b] == np.arange(len(pa))))
    if not len(ia):
        return f"no SIFT match of {len(pa)} x {len(pb)} features passes the epipolar, ratio and mutual tests"
    ib = best_b[ia]
    uv_a, uv_b, ratio = pa[ia], pb[ib], ratio[ia]
    za, zb = _triangulated_depths(va, vb, uv_a, uv_b)
    lo, hi = config.depth_range_m
    with np.errstate(invalid="ignore"):
        ok = (za >= lo) & (za <= hi) & (zb >= lo) & (zb <= hi)
    if not ok.any():
        return f"none of {len(ia)} SIFT matches triangulates inside depth_range_m {config.depth_range_m}"
    conf = 1.0 + (config.conf_max - 1.0) * (1.0 - (ratio[ok] / config.sift_ratio) ** 2)
    return Correspondences(a, b, *_budget(uv_a[ok], uv_b[ok], conf, a, b, config.max_matches_per_pair))


# --------------------------------------------------------------------------- records
def stereo_pair(scene: Scene, a: int, b: int, config: StereoConfig = StereoConfig()):
    """Both ordered predictions and correspondences of one unordered pair, or a drop reason (str)."""
    t0 = time.perf_counter()
    g = rectify_pair(scene, a, b, config)
    if isinstance(g, str):
        return g
    rectified = rectify_images(scene, g)
    disp = rectified_disparities(scene, g, config, rectified)
    depth, C, valid, tex = {}, {}, {}, {}
    for k in (a, b):
        v = scene.views[k]
        z, e = depth_on_original_grid(v, k, g, *disp[k])
        ok = np.isfinite(z)
        if ok.mean() < config.min_valid_fraction:
            return (f"only {ok.mean():.1%} of view {k}'s pixels have a left-right consistent disparity "
                    f"(< min_valid_fraction {config.min_valid_fraction:g})")
        lr_term = np.clip(1.0 - np.where(ok, e, np.inf) / config.lr_max_diff_px, 0.0, 1.0)
        tex[k] = _texture_term(v, config)
        C[k] = np.where(ok, 1.0 + (config.conf_max - 1.0) * lr_term * tex[k], 0.0).astype(np.float32)
        depth[k], valid[k] = _fill_holes(z), ok
    flow = rectified_flow(rectified[0], g, config) if config.matcher == "flow" else None
    preds, corrs = [], []
    for i, j in ((a, b), (b, a)):
        vi, vj = scene.views[i], scene.views[j]
        X_ii = backproject(pixel_grid(*vi.hw), depth[i].astype(np.float64), vi.K)
        X_ij = transform(vi.T_cam_world @ vj.T_world_cam, backproject(pixel_grid(*vj.hw), depth[j].astype(np.float64), vj.K))
        C_ij = np.where(X_ij[..., 2] > 0, C[j], 0.0)  # points of j behind camera i carry no information
        preds.append(PairPrediction(i, j, X_ii, X_ij, C[i], C_ij, C[i], C_ij))
        if flow is None:
            corrs.append(_disparity_matches(scene, i, j, depth[i], C[i], C[j], valid[i], config))
        else:
            corrs.append(_flow_matches(scene, i, j, g, flow, rectified[1], tex, config))
    diag = {"valid_fraction": {int(k): float(valid[k].mean()) for k in (a, b)}, "matcher": config.matcher,
            "n_matches": [len(c) for c in corrs],
            "baseline_m": g.baseline_m, "view_angle_deg": g.view_angle_deg, "nominal_depth_m": g.nominal_depth_m,
            "canvas_hw": list(g.canvas_hw), "disparity_range": [g.disp_min, g.disp_min + g.num_disp],
            "seconds": time.perf_counter() - t0}
    return preds, corrs, diag, {a: np.where(valid[a], depth[a], 0.0), b: np.where(valid[b], depth[b], 0.0)}


def stereo_predictions(scene: Scene, pairs: Optional[Sequence[tuple[int, int]]] = None,
                       config: StereoConfig = StereoConfig(), progress=None) -> StereoResult:
    """Run the stereo front end on unordered ``pairs`` (default: all i < j)."""
    n = len(scene)
    pairs = list(itertools.combinations(range(n), 2)) if pairs is None else [tuple(sorted(p)) for p in pairs]
    for a, b in pairs:
        if not (0 <= a < n and 0 <= b < n) or a == b:
            raise InputError(f"stereo front end: pair ({a}, {b}) is not a pair of distinct views of {n}")
    res = StereoResult()
    sift_cache: dict = {}
    items = progress.iterate(pairs, "stereo pair") if progress is not None else pairs
    for a, b in items:
        out = stereo_pair(scene, a, b, config)
        if isinstance(out, str):
            na, nb = scene.views[a].name, scene.views[b].name
            res.dropped.append((a, b, out))
            if not config.wide_pair_matches:
                log.warning("stereo: dropped pair (%s, %s): %s", na, nb, out)
                continue
            t0 = time.perf_counter()
            m = wide_pair_matches(scene, a, b, config, sift_cache)
            if isinstance(m, str):
                res.wide_pairs[(a, b)] = {"reason": m}
                log.warning("stereo: dropped pair (%s, %s): %s; no SIFT matches either: %s", na, nb, out, m)
            else:
                res.correspondences.append(m)
                res.wide_pairs[(a, b)] = {"n_matches": len(m), "seconds": time.perf_counter() - t0}
                log.warning("stereo: no depth prediction for pair (%s, %s): %s; using %d SIFT matches", na, nb,
                            out, len(m))
            continue
        preds, corrs, diag, _ = out
        res.predictions.extend(preds)
        res.correspondences.extend(corrs)
        res.diagnostics[(a, b)] = diag
    return res


def stereo_depth_maps(scene: Scene, pairs: Optional[Sequence[tuple[int, int]]] = None,
                      config: StereoConfig = StereoConfig()) -> dict:
    """{(a, b): {view: depth on its grid, 0 = none}} of every kept pair (for evaluation and plots)."""
    n = len(scene)
    pairs = list(itertools.combinations(range(n), 2)) if pairs is None else [tuple(sorted(p)) for p in pairs]
    out = {}
    for a, b in pairs:
        r = stereo_pair(scene, a, b, config)
        if not isinstance(r, str):
            out[(a, b)] = r[3]
    return out


def run_stereo_frontend(scene: Scene, config: StereoConfig = StereoConfig(), progress=None) -> StereoResult:
    """All pairs; raise DegenerateError naming every view left without a usable pair (and why)."""
    res = stereo_predictions(scene, None, config, progress)
    lonely = res.views_without_pairs(len(scene))
    if lonely:
        why = "; ".join(f"({scene.views[i].name}, {scene.views[j].name}): {r}" for i, j, r in res.dropped
                        if i in lonely or j in lonely)
        raise DegenerateError(f"stereo front end: view(s) {', '.join(scene.views[k].name for k in lonely)} have no "
                              f"usable stereo partner (add views between them or relax StereoConfig); {why}")
    return res


def stereo_report(scene: Scene, res: StereoResult) -> dict:
    """JSON-ready summary of the front end for report.json."""
    name = lambda k: scene.views[k].name  # noqa: E731
    return {"frontend": "stereo",
            "pairs": [{"views": [name(a), name(b)], **{k: v for k, v in d.items() if k != "valid_fraction"},
                       "valid_fraction": [d["valid_fraction"][a], d["valid_fraction"][b]]}
                      for (a, b), d in res.diagnostics.items()],
            "matcher": res.diagnostics and next(iter(res.diagnostics.values())).get("matcher"),
            "n_correspondences": int(sum(len(c) for c in res.correspondences)),
            "dropped_pairs": [{"views": [name(a), name(b)], "reason": r, **res.wide_pairs.get((a, b), {})}
                              for a, b, r in res.dropped]}
