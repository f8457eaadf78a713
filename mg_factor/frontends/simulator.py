"""MASt3R-like two-view predictions and correspondences simulated from exact ground truth.

For an ordered pair (i, j) MASt3R returns, in camera i's frame and at one unknown scale, the pointmaps
X_i^i (image i's pixels) and X_i^j (image j's pixels), their confidences C, descriptors D and descriptor
confidences Q. This module turns a scene with exact depth (``mg_factor.datasets.synthetic``) into such
predictions with a documented, seeded error model (see ``docs/simulator.md``):

* one scale ``s_ij`` per ordered pair, log-normal around 1 (applied to X_ii and X_ij);
* a smooth, low-frequency multiplicative depth distortion per (pair, image) -- random 2D cosines plus a
  small depth-dependent warp -- with zero *median* in log depth over the image, so the view's depth of
  pair (i, j) is ``s_ij * Z_gt`` up to zero-median errors and the true pair scale is well defined;
* depth-proportional per-pixel noise whose std grows with a per-pixel "difficulty" (depth
  discontinuities, grazing angles, distance, not seen by the other view);
* flying pixels in a band of a few pixels at depth discontinuities (depth interpolated between the local
  foreground and background);
* confidences C (>= 1, about 16 on easy pixels) and Q (about 10 on easy pixels) that fall with the same
  difficulty, so they are anticorrelated with the error;
* X_ij carries its own distortion and a small relative-pose error;
* descriptors: random Fourier features of the world point (identical for the same surface point in every
  view and pair), L2-normalised, plus per-prediction noise.

Correspondences (until a real dense matcher exists) come from **ground-truth reprojection**: a stride grid
of pixels of i is reprojected through the exact depth into j, kept when visible there, perturbed by
sub-pixel noise, and a share is replaced by outliers (some with high confidence). Confidence is
``sqrt(Q_ii(x_i) Q_ij(x_j))`` (paper eq. 3); nothing is filtered by tau_Q here.

Every random draw of pair (i, j) comes from ``numpy.random.default_rng([seed, i, j, stream])``: results
for a pair do not depend on which other pairs are simulated, and simulate_correspondences reproduces the
Q maps of simulate_predictions for the same seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import cv2
import numpy as np

from mg_factor.errors import InputError
from mg_factor.types import Correspondences, PairPrediction, Scene, View, backproject, pixel_grid, project, \
    sample_bilinear


@dataclass(frozen=True)
class SimulatorConfig:
    """MASt3R-like error model. Log quantities are natural-log (0.01 = about 1 %)."""

    # ---- scale
    scale_log_sigma: float = 0.15
    """Std of log s_ij, the per-ordered-pair global scale (MASt3R is only roughly metric). Default 0.15."""
    scale_log_mean: float = 0.0
    """Mean of log s_ij. Default 0 (s_ij log-normal around 1)."""
    # ---- smooth distortion (per pair and image)
    distortion_log_rms: float = 0.012
    """RMS over the image of the low-frequency cosine part of the log-depth distortion. Default 0.012."""
    distortion_n_waves: int = 6
    """Number of random 2D cosines in that field. Default 6."""
    distortion_cycles: tuple[float, float] = (0.25, 1.5)
    """Range of their spatial frequency, cycles per image side (u / W, v / H). Default (0.25, 1.5)."""
    depth_warp_log_sigma: float = 0.004
    """Std of g in the depth warp g * (log Z - median log Z) added to the log distortion (layers at
    different depths shift differently). Default 0.004."""
    # ---- per-pixel noise and flying pixels
    pixel_noise_log_sigma: float = 0.002
    """Std of the per-pixel log-depth noise at an easy pixel (difficulty 1); scales with difficulty.
    Default 0.002 (0.2 %)."""
    pixel_noise_dof: float = float("inf")
    """Degrees of freedom of the per-pixel log-depth noise: inf = Gaussian (default); a finite value draws
    Student-t noise with that many dof and scale ``pixel_noise_log_sigma * u`` (heavy tails; the variance
    is infinite for dof <= 2). Families draw 2-5."""
    edge_log_jump: float = 0.04
    """A depth discontinuity is a 4-neighbour |log Z jump| above this. Default 0.04."""
    flying_band_px: int = 2
    """Flying pixels lie within this distance of a discontinuity, pixels. Default 2."""
    flying_fraction: float = 0.6
    """Share of band pixels that fly; a flying pixel at distance r px from the edge moves a share
    U(0, 1) * (1 - r / (flying_band_px + 1)) of the way to the other side's depth. Default 0.6."""
    edge_bleed_px: int = 0
    """Edge bleeding (foreground fattening): background pixels within this many pixels of a discontinuity
    take the nearby foreground depth, and the confidences of an interior pixel (the edge term is left out
    of their difficulty: confidently wrong), as network heads smear depth across edges. 0 = off (default);
    families draw 1-5 px."""
    # ---- per-pair affine bias and radial warp (part of the log distortion, so still zero median)
    affine_offset_rel_sigma: float = 0.0
    """Std of the per-(pair, image) additive depth offset b / median(Z): depth Z -> Z + b before the pair
    scale, so near and far surfaces are scaled differently (an affine depth bias; the multiplicative part
    is s_ij). Unitless (0.02 = 2 % of the median depth). Default 0; families draw 1-4 %."""
    radial_warp_log_sigma: float = 0.0
    """Std of k in the per-(pair, image) radial warp k * (r / r_corner)^2 added to the log distortion,
    r = distance to the image centre in pixels (lens-like bowl / dome). Default 0; families draw 1-4 %."""
    # ---- difficulty: log u = sum of the terms below, clipped to [-0.5, difficulty_log_max]
    edge_weight: float = 2.0
    """log-difficulty added at a discontinuity, decaying as exp(-dist / edge_falloff_px). Default 2.0."""
    edge_falloff_px: float = 3.0
    """Decay length of the edge term, pixels. Default 3."""
    grazing_weight: float = 1.0
    """log-difficulty per unit of (1 - |cos angle(normal, ray)|). Default 1.0."""
    far_weight: float = 0.5
    """log-difficulty per unit of log(Z / reference_depth_m). Default 0.5."""
    reference_depth_m: float = 0.6
    """Depth of an 'easy' pixel, metres. Default 0.6."""
    nonoverlap_weight: float = 0.7
    """log-difficulty for a pixel whose surface point the other view of the pair does not see. Default 0.7."""
    flying_weight: float = 1.0
    """Extra log-difficulty (confidence drop) at flying pixels. Default 1.0."""
    difficulty_log_max: float = 3.0
    """Upper clip of log-difficulty. Default 3."""
    # ---- confidences
    conf_easy: float = 15.0
    """C - 1 at an easy pixel (C >= 1, MASt3R style). Default 15."""
    conf_gain: float = 1.0
    """C - 1 = conf_easy * difficulty^-conf_gain * jitter. Default 1."""
    conf_jitter_log_sigma: float = 0.25
    """Std of the log-normal per-pixel jitter of C - 1. Default 0.25."""
    q_easy: float = 10.0
    """Descriptor confidence Q at an easy pixel (tau_Q = 3 keeps most good matches). Default 10."""
    q_gain: float = 1.0
    """Q = q_easy * difficulty^-q_gain * exp(-q_nonoverlap_log [not co-visible]) * jitter. Default 1."""
    q_nonoverlap_log: float = 1.0
    """Extra log drop of Q where the other view does not see the point. Default 1.0."""
    q_jitter_log_sigma: float = 0.3
    """Std of the log-normal per-pixel jitter of Q. Default 0.3."""
    # ---- descriptors
    descriptors: bool = True
    """Produce D_ii / D_ij (H x W x descriptor_dim float32 each; ~14 MB per map at 512x288). Default True."""
    descriptor_dim: int = 24
    """Descriptor dimension. Default 24."""
    descriptor_wavelengths_m: tuple[float, float] = (0.004, 0.03)
    """Log-uniform wavelength range of the random Fourier features of the world point, metres
    (at 512x288 and 0.6 m: median cosine similarity 0.92 at the true match, 0.83 / 0.63 / 0.37 at 1 / 2 / 3 px off). Default (0.004, 0.03)."""
    descriptor_noise_sigma: float = 0.04
    """Std per component of the noise added before re-normalising (x difficulty, capped at 4). Default 0.04."""
    descriptor_cell_m: float = 0.0
    """> 0: locally flat descriptors, a random unit vector per cubic world cell of this side (metres; a
    random grid offset per descriptor_seed) instead of the Fourier features, so the descriptor 1-3 px off
    the true match equals the one at the match (argmax in a window picks noise). 0 = off (default);
    families draw 5-20 mm. The signal-to-noise ratio at an easy pixel is
    1 / (descriptor_noise_sigma * sqrt(descriptor_dim)) (0.04: 5.1; families draw it down to 2)."""
    descriptor_seed: int = 0
    """Seed of the (scene-wide) Fourier features; the same for every pair so descriptors match. Default 0."""
    # ---- relative pose error of X_ij
    relpose_rot_sigma_deg: float = 0.2
    """Std of the rotation error (random axis) applied to X_ij about camera i, degrees. Default 0.2."""
    relpose_trans_sigma_m: float = 0.002
    """Std per axis of the translation error of X_ij (before scaling), metres. Default 0.002."""
    # ---- visibility and correspondences
    visibility_rel_tol: float = 0.02
    """Depth test: a reprojected point is visible when |z - Z_other| < tol * z. Default 0.02."""
    match_stride_px: int = 4
    """Grid stride of the simulated correspondences in image i, pixels. Default 4."""
    match_noise_px: float = 0.3
    """Std per axis of the inliers' sub-pixel noise in image j, pixels. Default 0.3."""
    outlier_share: float = 0.03
    """Share of the visible matches replaced by outliers. Default 0.03."""
    outlier_high_conf_share: float = 0.5
    """Share of the outliers that keep an inlier-like confidence (the rest: x U(0.05, 0.3)). Default 0.5."""
    outlier_px: tuple[float, float] = (4.0, 80.0)
    """Outlier displacement from the true match, log-uniform, pixels. Default (4, 80)."""

    @classmethod
    def smooth(cls) -> "SimulatorConfig":
        """Smooth-error dominated (the default, like a network's output)."""
        return cls()

    @classmethod
    def pixel_noise(cls) -> "SimulatorConfig":
        """Per-pixel-noise heavy: 1 % per-pixel depth noise, weaker smooth distortion."""
        return cls(distortion_log_rms=0.004, depth_warp_log_sigma=0.001, pixel_noise_log_sigma=0.01)


# --------------------------------------------------------------------------- error families
@dataclass(frozen=True)
class FamilyRanges:
    """Ranges the error families draw their parameters from, once per scene (seeded).

    Each (lo, hi) is sampled uniformly unless the field says log-uniform. Every family draws the scene
    scale; each adds its own error kind on top of the default (smooth) model. See docs/simulator.md.
    """

    scene_scale: tuple[float, float] = (0.5, 2.0)
    """exp(scale_log_mean), the scene-wide metric scale error common to all pairs (unitless, log-uniform);
    the per-pair spread scale_log_sigma stays on top. Default (0.5, 2)."""
    descriptor_cell_m: tuple[float, float] = (0.005, 0.02)
    """Side of the world cells of the locally flat descriptors, metres (log-uniform). Default (5, 20) mm."""
    descriptor_snr: tuple[float, float] = (2.0, 5.0)
    """Descriptor signal-to-noise ratio at an easy pixel, 1 / (descriptor_noise_sigma sqrt(dim)); the noise
    still grows with the difficulty (x up to 4). Default (2, 5)."""
    noise_dof: tuple[float, float] = (2.0, 5.0)
    """Student-t degrees of freedom of the per-pixel log-depth noise. Default (2, 5)."""
    noise_log_sigma: tuple[float, float] = (0.003, 0.008)
    """Scale of that Student-t noise at an easy pixel (log depth; 0.005 = 0.5 %). Default (0.003, 0.008)."""
    affine_offset_rel_sigma: tuple[float, float] = (0.01, 0.04)
    """Std of the per-(pair, image) depth offset relative to the median depth. Default (1, 4) %."""
    radial_warp_log_sigma: tuple[float, float] = (0.01, 0.04)
    """Std of the per-(pair, image) radial warp coefficient (log depth at the image corner). Default (1, 4) %."""
    edge_bleed_px: tuple[int, int] = (1, 5)
    """Edge bleeding width, pixels (integer, inclusive). Default (1, 5)."""
    weak_conf_gain: tuple[float, float] = (0.0, 0.3)
    """conf_gain = q_gain of the weak-confidence family (default model: 1): how strongly C and Q follow the
    difficulty. Default (0, 0.3)."""
    weak_conf_jitter_log_sigma: tuple[float, float] = (0.6, 1.0)
    """Log-normal jitter of C - 1 and of Q in the weak-confidence family (default model: 0.25 / 0.3).
    Default (0.6, 1.0)."""


FAMILIES = ("smooth", "pixel_noise", "flat_descriptors", "heavy_tail", "warp_bias", "edge_bleed", "weak_conf",
            "mixed")
"""Named front-end error families; ``random`` (see family_config) draws one of the last six per scene."""
_DRAWN_FAMILIES = FAMILIES[2:]


def _uniform(rng: np.random.Generator, r, log: bool = False) -> float:
    lo, hi = float(r[0]), float(r[1])
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if log else float(rng.uniform(lo, hi))


def family_config(name: str, seed: int, ranges: FamilyRanges = FamilyRanges()) -> tuple[str, SimulatorConfig]:
    """(family name, SimulatorConfig) of ``name`` for scene ``seed``; parameters drawn from ``ranges``.

    ``smooth`` and ``pixel_noise`` are the fixed presets (nothing drawn). ``random`` first draws one of
    flat_descriptors / heavy_tail / warp_bias / edge_bleed / weak_conf / mixed from the seed, and the
    returned name is the drawn family. ``mixed`` draws every error kind at once. The draws come from
    ``default_rng([seed, 0xFA11, family index])``: the same seed gives the same parameters.
    """
    if name == "random":
        name = _DRAWN_FAMILIES[int(np.random.default_rng([int(seed), 0xFA11]).integers(len(_DRAWN_FAMILIES)))]
    if name not in FAMILIES:
        raise InputError(f"unknown simulator family '{name}', choose from {', '.join(FAMILIES + ('random',))}")
    if name == "smooth":
        return name, SimulatorConfig.smooth()
    if name == "pixel_noise":
        return name, SimulatorConfig.pixel_noise()
    rng = np.random.default_rng([int(seed), 0xFA11, FAMILIES.index(name)])
    r = ranges
    kw: dict = {"scale_log_mean": float(np.log(_uniform(rng, r.scene_scale, log=True)))}
    every = name == "mixed"
    if every or name == "flat_descriptors":
        snr = _uniform(rng, r.descriptor_snr)
        kw.update(descriptor_cell_m=_uniform(rng, r.descriptor_cell_m, log=True),
                  descriptor_noise_sigma=1.0 / (snr * np.sqrt(SimulatorConfig.descriptor_dim)))
    if every or name == "heavy_tail":
        kw.update(pixel_noise_dof=_uniform(rng, r.noise_dof), pixel_noise_log_sigma=_uniform(rng, r.noise_log_sigma))
    if every or name == "warp_bias":
        kw.update(affine_offset_rel_sigma=_uniform(rng, r.affine_offset_rel_sigma),
                  radial_warp_log_sigma=_uniform(rng, r.radial_warp_log_sigma))
    if every or name == "edge_bleed":
        kw.update(edge_bleed_px=int(rng.integers(r.edge_bleed_px[0], r.edge_bleed_px[1] + 1)))
    if every or name == "weak_conf":
        gain, jit = _uniform(rng, r.weak_conf_gain), _uniform(rng, r.weak_conf_jitter_log_sigma)
        kw.update(conf_gain=gain, q_gain=gain, conf_jitter_log_sigma=jit, q_jitter_log_sigma=jit)
    return name, SimulatorConfig(**kw)


@dataclass(frozen=True)
class PairTruth:
    """Ground truth of one simulated pair.

    Attributes:
        i, j: view indices.
        scale: s_ij; X_ii depth = s_ij * Z_gt_i * exp(log_distortion_ii + noise) off flying pixels.
        log_distortion_ii, log_distortion_ij: H x W smooth log-depth distortion (zero median each).
        flying_ii, flying_ij: H x W bool, pixels replaced by flying depth.
        R_err, t_err: relative-pose error applied to X_ij in camera i (X = s (R_err p + t_err)).
        log_difficulty_ii, log_difficulty_ij: H x W log u; per-pixel log-depth noise std is
            pixel_noise_log_sigma * u (flying and bleeding pixels excluded).
        bleed_ii, bleed_ij: H x W bool, background pixels that took the foreground depth (edge bleeding).
    """

    i: int
    j: int
    scale: float
    log_distortion_ii: np.ndarray
    log_distortion_ij: np.ndarray
    flying_ii: np.ndarray
    flying_ij: np.ndarray
    R_err: np.ndarray
    t_err: np.ndarray
    log_difficulty_ii: np.ndarray
    log_difficulty_ij: np.ndarray
    bleed_ii: np.ndarray
    bleed_ij: np.ndarray


@dataclass(frozen=True)
class CorrespondenceTruth:
    """Ground truth of simulated correspondences: true match in j and the outlier flags."""

    uv_j_true: np.ndarray
    is_outlier: np.ndarray


# --------------------------------------------------------------------------- public API
def all_ordered_pairs(n: int) -> list[tuple[int, int]]:
    """All ordered pairs (i, j), i != j, of n views."""
    return [(i, j) for i in range(n) for j in range(n) if i != j]


def simulate_predictions(scene: Scene, pairs: Sequence[tuple[int, int]],
                         config: SimulatorConfig = SimulatorConfig(), seed: int = 0) -> list[PairPrediction]:
    """MASt3R-like predictions for each ordered pair."""
    return [p for p, _ in simulate_predictions_with_truth(scene, pairs, config, seed)]


def simulate_predictions_with_truth(scene: Scene, pairs: Sequence[tuple[int, int]],
                                    config: SimulatorConfig = SimulatorConfig(), seed: int = 0
                                    ) -> list[tuple[PairPrediction, PairTruth]]:
    """Predictions plus their ground truth (scale, distortion fields, flying masks, pose error)."""
    gt = _GroundTruth(scene, config)
    return [_simulate_pair(gt, i, j, config, seed) for i, j in _check_pairs(scene, pairs)]


def simulate_correspondences(scene: Scene, pairs: Sequence[tuple[int, int]],
                             config: SimulatorConfig = SimulatorConfig(), seed: int = 0) -> list[Correspondences]:
    """Correspondences from ground-truth reprojection + sub-pixel noise + outliers, NOT filtered by tau_Q."""
    return [c for c, _ in simulate_correspondences_with_truth(scene, pairs, config, seed)]


def simulate_correspondences_with_truth(scene: Scene, pairs: Sequence[tuple[int, int]],
                                        config: SimulatorConfig = SimulatorConfig(), seed: int = 0
                                        ) -> list[tuple[Correspondences, CorrespondenceTruth]]:
    """Correspondences plus their true matches in j and outlier flags."""
    gt = _GroundTruth(scene, config)
    return [_simulate_matches(gt, i, j, config, seed) for i, j in _check_pairs(scene, pairs)]


def true_pair_scale(i: int, j: int, config: SimulatorConfig = SimulatorConfig(), seed: int = 0) -> float:
    """s_ij of the ordered pair (i, j): the factor between X_ii's depth and the exact depth."""
    rng = _rng(seed, i, j, _S_SCALE)
    return float(np.exp(config.scale_log_mean + config.scale_log_sigma * rng.standard_normal()))


def true_scale(depth_est: np.ndarray, depth_gt: np.ndarray, mask: Optional[np.ndarray] = None) -> float:
    """Scale s with s * depth_est ~ depth_gt: exp(median log(depth_gt / depth_est)) over valid pixels.

    This is the definition of a depth map's true scale used with the simulator: the smooth distortion has
    zero median in log depth over each image, so for X_ii of pair (i, j) it returns 1 / s_ij up to the
    per-pixel noise and flying pixels (measured |error| < 1e-3).
    """
    ok = (depth_est > 0) & (depth_gt > 0) & np.isfinite(depth_est)
    if mask is not None:
        ok &= mask
    if not np.any(ok):
        raise InputError("true_scale: no pixel with both an estimate and ground truth")
    return float(np.exp(np.median(np.log(depth_gt[ok].astype(np.float64) / depth_est[ok]))))


def true_correspondence(scene: Scene, i: int, j: int, uv_i: np.ndarray,
                        rel_tol: float = 0.02) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True match in view j of float pixels ``uv_i`` (N x 2) of view i, from the exact depths.

    Depth at a non-integer pixel is bilinear where the 2x2 neighbourhood is smooth, else the nearest
    pixel's (never a blend across an edge). Returns (uv_j N x 2, z_j N depth in camera j,
    visible N bool: in front of camera j, inside image j and passing the depth test with ``rel_tol``).
    """
    vi, vj = scene.views[i], scene.views[j]
    for v in (vi, vj):
        if v.depth is None:
            raise InputError(f"view '{v.name}': field 'depth' is missing; true correspondences need depth")
    uv_i = np.asarray(uv_i, dtype=np.float64).reshape(-1, 2)
    z = _depth_at(vi.depth, uv_i)
    return _reproject(vi, vj, uv_i, z, rel_tol)


# --------------------------------------------------------------------------- internals
_MAX_LOG_NOISE = float(np.log(2.0))
_S_SCALE, _S_DIST_I, _S_DIST_J, _S_NOISE_I, _S_NOISE_J, _S_CONF, _S_Q, _S_DESC, _S_POSE, _S_MATCH = range(10)


def _tf(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``transform`` on (..., 3) arrays, written out per row: ~10x faster than a tall-skinny BLAS matmul
    (which is slow and thread-contended on small CPU machines)."""
    out = np.empty(p.shape, dtype=np.float64)
    for r in range(3):
        out[..., r] = p[..., 0] * T[r, 0] + p[..., 1] * T[r, 1] + p[..., 2] * T[r, 2] + T[r, 3]
    return out


def _rng(seed: int, i: int, j: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(i), int(j), stream])


def _check_pairs(scene: Scene, pairs) -> list[tuple[int, int]]:
    n = len(scene)
    out = []
    for p in pairs:
        i, j = int(p[0]), int(p[1])
        if not (0 <= i < n and 0 <= j < n) or i == j:
            raise InputError(f"simulator: pair ({i}, {j}) is not an ordered pair of distinct views of "
                             f"scene '{scene.name}' ({n} views)")
        out.append((i, j))
    for v in scene.views:
        if v.depth is None or np.any(v.depth <= 0):
            raise InputError(f"view '{v.name}': field 'depth' must be complete (> 0 everywhere) to simulate "
                             "predictions from it")
    return out


def _depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    H, W = depth.shape
    z_bil = sample_bilinear(depth.astype(np.float64), uv)
    u0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, W - 2)
    v0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, H - 2)
    quad = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], 1)
    smooth = quad.max(1) <= quad.min(1) * 1.02
    un = np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1)
    vn = np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1)
    return np.where(smooth, z_bil, depth[vn, un].astype(np.float64))


def _reproject(vi: View, vj: View, uv_i: np.ndarray, z_i: np.ndarray, rel_tol: float):
    H, W = vj.hw
    p_w = _tf(vi.T_world_cam, backproject(uv_i, z_i, vi.K))
    uv_j, z_j = project(_tf(vj.T_cam_world, p_w), vj.K)
    inside = (z_j > 0) & (uv_j[:, 0] >= 0) & (uv_j[:, 0] <= W - 1) & (uv_j[:, 1] >= 0) & (uv_j[:, 1] <= H - 1)
    un = np.clip(np.rint(uv_j[:, 0]), 0, W - 1).astype(int)
    vn = np.clip(np.rint(uv_j[:, 1]), 0, H - 1).astype(int)
    visible = inside & (np.abs(vj.depth[vn, un] - z_j) < rel_tol * np.abs(z_j))
    return uv_j, z_j, visible


class _GroundTruth:
    """Per-view quantities derived from exact depth, computed once and shared by all pairs."""

    def __init__(self, scene: Scene, config: SimulatorConfig):
        self.scene, self.config = scene, config
        H, W = scene.hw
        self.uv = pixel_grid(H, W)
        self._views: dict[int, dict] = {}
        self._covis: dict[tuple[int, int], np.ndarray] = {}
        self._desc_W = self._desc_b = None

    def view(self, k: int) -> dict:
        if k not in self._views:
            self._views[k] = self._view_terms(self.scene.views[k])
        return self._views[k]

    def _view_terms(self, v: View) -> dict:
        c = self.config
        Z = v.depth.astype(np.float64)
        P = backproject(self.uv, Z, v.K)
        logZ = np.log(Z)
        # Discontinuities: any 4-neighbour log-depth jump above the threshold marks both sides.
        jump = np.zeros(Z.shape, bool)
        dh = np.abs(np.diff(logZ, axis=1)) > c.edge_log_jump
        dv = np.abs(np.diff(logZ, axis=0)) > c.edge_log_jump
        jump[:, 1:] |= dh
        jump[:, :-1] |= dh
        jump[1:, :] |= dv
        jump[:-1, :] |= dv
        dist = cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 3) if jump.any() \
            else np.full(Z.shape, 1e6, np.float32)
        # Surface normal from the depth map's point gradients; cosine with the viewing ray.
        du = np.gradient(P, axis=1)
        dv_ = np.gradient(P, axis=0)
        n = np.cross(du, dv_)
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        ray = P / np.linalg.norm(P, axis=-1, keepdims=True)
        cos = np.abs(np.sum(n * ray, axis=-1))
        logu = (c.edge_weight * np.exp(-dist / c.edge_falloff_px) + c.grazing_weight * (1 - cos)
                + c.far_weight * np.log(Z / c.reference_depth_m))
        # Flying pixels move towards the other side of the nearest discontinuity: the local background
        # (window max) for a foreground pixel, the local foreground (window min) for a background one.
        win = np.ones((2 * c.flying_band_px + 3,) * 2, np.uint8)
        zmin = cv2.erode(Z.astype(np.float32), win).astype(np.float64)
        zmax = cv2.dilate(Z.astype(np.float32), win).astype(np.float64)
        other = np.where(Z - zmin < zmax - Z, zmax, zmin)
        reach = np.clip(1.0 - dist / (c.flying_band_px + 1.0), 0.0, 1.0)
        terms = {"Z": Z, "logZ": logZ, "P_world": _tf(v.T_world_cam, P), "dist": dist, "logu": logu,
                 "band": dist <= c.flying_band_px, "other": other, "reach": reach,
                 "bleed": np.zeros(Z.shape, bool), "fg": Z}
        if c.edge_bleed_px > 0:
            # Background pixels near an edge take the depth of the nearest-in-window foreground.
            w = int(c.edge_bleed_px)
            fg = cv2.erode(Z.astype(np.float32), np.ones((2 * w + 1,) * 2, np.uint8)).astype(np.float64)
            bleed = (dist <= w) & (logZ - np.log(fg) > c.edge_log_jump)
            terms["bleed"], terms["fg"] = bleed, fg
            # The network takes them for foreground interior: no edge term in their difficulty, so their
            # confidences C, Q are those of easy pixels (confidently wrong).
            terms["logu"] = np.where(bleed, logu - c.edge_weight * np.exp(-dist / c.edge_falloff_px), logu)
        return terms

    def covis(self, a: int, b: int) -> np.ndarray:
        """H x W bool: pixel of view a is seen by view b (inside, in front, depth test)."""
        if (a, b) not in self._covis:
            va, vb = self.scene.views[a], self.scene.views[b]
            H, W = va.hw
            _, _, vis = _reproject(va, vb, self.uv.reshape(-1, 2), self.view(a)["Z"].reshape(-1),
                                   self.config.visibility_rel_tol)
            self._covis[(a, b)] = vis.reshape(H, W)
        return self._covis[(a, b)]

    def descriptors(self, k: int) -> np.ndarray:
        """Noise-free H x W x d descriptors of view k (random Fourier features of the world point)."""
        t = self.view(k)
        if "D" not in t:
            c = self.config
            if self._desc_W is None:
                rng = np.random.default_rng([c.descriptor_seed, 0xDE5C])
                d = rng.normal(size=(c.descriptor_dim, 3))
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                wl = np.exp(rng.uniform(*np.log(c.descriptor_wavelengths_m), c.descriptor_dim))
                self._desc_W = d * (2 * np.pi / wl)[:, None]
                self._desc_b = rng.uniform(0, 2 * np.pi, c.descriptor_dim)
            if c.descriptor_cell_m > 0:
                D = _cell_descriptors(t["P_world"], c)
            else:
                P = t["P_world"].astype(np.float32)
                Wd = self._desc_W.astype(np.float32)
                D = np.cos(P[..., :1] * Wd[:, 0] + P[..., 1:2] * Wd[:, 1] + P[..., 2:] * Wd[:, 2]
                           + self._desc_b.astype(np.float32))
            t["D"] = D / np.sqrt(np.einsum("hwk,hwk->hw", D, D))[..., None]
        return t["D"]


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """A well-mixed 64-bit hash of uint64 ``x`` (SplitMix64's finaliser; wraps modulo 2^64 by design)."""
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def _cell_descriptors(P_world: np.ndarray, c: SimulatorConfig) -> np.ndarray:
    """Locally flat descriptors: one pseudo-random vector per world cell, the same in every view.

    The vector is a hash of the integer cell index (not a draw in visiting order), so every view and pair
    agrees on it without shared state.
    """
    off = np.random.default_rng([c.descriptor_seed, 0xCE11]).uniform(0, c.descriptor_cell_m, 3)
    idx = np.floor((P_world - off) / c.descriptor_cell_m).astype(np.int64)
    key = (idx[..., 0] * 73856093) ^ (idx[..., 1] * 19349663) ^ (idx[..., 2] * 83492791)
    key = key.astype(np.uint64) ^ (np.uint64(c.descriptor_seed) << np.uint64(40))
    with np.errstate(over="ignore"):
        comp = [_splitmix64(key * np.uint64(c.descriptor_dim) + np.uint64(k)) for k in range(c.descriptor_dim)]
    # top 24 bits -> uniform in [-0.5, 0.5)
    D = np.stack([(h >> np.uint64(40)).astype(np.float32) / np.float32(2 ** 24) - np.float32(0.5) for h in comp],
                 axis=-1)
    return D


def _log_distortion(rng: np.random.Generator, logZ: np.ndarray, c: SimulatorConfig) -> np.ndarray:
    """Log-depth distortion field: random cosines (exact RMS) + depth warp + affine offset + radial warp,
    shifted to zero median."""
    H, W = logZ.shape
    field = np.zeros((H, W))
    u = np.arange(W) / W
    v = np.arange(H) / H
    for _ in range(c.distortion_n_waves):
        f = rng.uniform(*c.distortion_cycles)
        ang = rng.uniform(0, 2 * np.pi)
        a = 2 * np.pi * f * np.cos(ang) * u + rng.uniform(0, 2 * np.pi)
        b = 2 * np.pi * f * np.sin(ang) * v
        amp = rng.uniform(0.5, 1.0)
        field += amp * (np.cos(b)[:, None] * np.cos(a)[None, :] - np.sin(b)[:, None] * np.sin(a)[None, :])
    field -= field.mean()
    rms = np.sqrt(np.mean(field ** 2))
    if rms > 0:
        field *= c.distortion_log_rms / rms
    g = c.depth_warp_log_sigma * rng.standard_normal()
    field += g * (logZ - np.median(logZ))
    # Drawn after the original terms, so configs without these parts reproduce earlier outputs exactly.
    b_rel = c.affine_offset_rel_sigma * rng.standard_normal()
    k_rad = c.radial_warp_log_sigma * rng.standard_normal()
    if b_rel != 0.0:
        # Z -> Z + b with b relative to the median depth; keep 1 + b / Z > 0.5 (no sign flips).
        Z = np.exp(logZ)
        field += np.log(np.maximum(1.0 + b_rel * np.median(Z) / Z, 0.5))
    if k_rad != 0.0:
        r2 = ((u * W - (W - 1) / 2)[None, :] ** 2 + (v * H - (H - 1) / 2)[:, None] ** 2) / ((W / 2) ** 2 + (H / 2) ** 2)
        field += k_rad * r2
    return field - np.median(field)


def _predicted_depth(gt: _GroundTruth, a: int, b: int, scale: float, rng_dist, rng_noise,
                     c: SimulatorConfig):
    """Depth of view a as predicted in a pair with view b (before any frame change) + truth parts."""
    t = gt.view(a)
    H, W = t["Z"].shape
    d = _log_distortion(rng_dist, t["logZ"], c)
    logu = t["logu"] + c.nonoverlap_weight * (~gt.covis(a, b))
    logu = np.clip(logu, -0.5, c.difficulty_log_max)
    Z = t["Z"] * np.exp(d)
    # Flying pixels: interpolated between foreground and background, farther the nearer the edge.
    fly = t["band"] & (rng_noise.random((H, W)) < c.flying_fraction)
    w = rng_noise.random((H, W)) * t["reach"]
    Z = np.where(fly, Z + w * (t["other"] * np.exp(d) - Z), Z)
    bleed = t["bleed"]
    if bleed.any():
        Z = np.where(bleed, t["fg"] * np.exp(d), Z)
        fly = fly & ~bleed
    shape = (H, W)
    unit = rng_noise.standard_normal(shape) if not np.isfinite(c.pixel_noise_dof) \
        else rng_noise.standard_t(c.pixel_noise_dof, shape)
    # Clipped at a factor of 2 (never reached by Gaussian noise; keeps Student-t draws finite and positive).
    noise = np.clip(unit * (c.pixel_noise_log_sigma * np.exp(logu)), -_MAX_LOG_NOISE, _MAX_LOG_NOISE)
    Z = scale * Z * np.exp(noise)
    logu_c = np.clip(logu + c.flying_weight * fly, -0.5, c.difficulty_log_max)
    return Z, d, fly, bleed, logu, logu_c


def _q_map(gt: _GroundTruth, a: int, b: int, rng: np.random.Generator, c: SimulatorConfig) -> np.ndarray:
    t = gt.view(a)
    logu = np.clip(t["logu"] + c.nonoverlap_weight * (~gt.covis(a, b)), -0.5, c.difficulty_log_max)
    logq = -c.q_gain * logu - c.q_nonoverlap_log * (~gt.covis(a, b)) + \
        c.q_jitter_log_sigma * rng.standard_normal(logu.shape)
    return (c.q_easy * np.exp(logq)).astype(np.float32)


def _pair_q(gt: _GroundTruth, i: int, j: int, seed: int, c: SimulatorConfig):
    rng = _rng(seed, i, j, _S_Q)
    return _q_map(gt, i, j, rng, c), _q_map(gt, j, i, rng, c)


def _small_rotation(rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(sigma_deg) * rng.standard_normal()
    return cv2.Rodrigues(axis * ang)[0]


def _simulate_pair(gt: _GroundTruth, i: int, j: int, c: SimulatorConfig, seed: int):
    scene = gt.scene
    vi, vj = scene.views[i], scene.views[j]
    s = true_pair_scale(i, j, c, seed)
    Zi, d_i, fly_i, bl_i, lu_i, lu_ci = _predicted_depth(gt, i, j, 1.0, _rng(seed, i, j, _S_DIST_I),
                                                         _rng(seed, i, j, _S_NOISE_I), c)
    Zj, d_j, fly_j, bl_j, lu_j, lu_cj = _predicted_depth(gt, j, i, 1.0, _rng(seed, i, j, _S_DIST_J),
                                                         _rng(seed, i, j, _S_NOISE_J), c)
    X_ii = (s * backproject(gt.uv, Zi, vi.K)).astype(np.float32)
    rng_pose = _rng(seed, i, j, _S_POSE)
    R_err = _small_rotation(rng_pose, c.relpose_rot_sigma_deg)
    t_err = c.relpose_trans_sigma_m * rng_pose.standard_normal(3)
    T_ci_cj = vi.T_cam_world @ vj.T_world_cam
    T_err = np.eye(4)
    T_err[:3, :3], T_err[:3, 3] = R_err, t_err
    X_ij = (s * _tf(T_err @ T_ci_cj, backproject(gt.uv, Zj, vj.K))).astype(np.float32)
    rng_c = _rng(seed, i, j, _S_CONF)
    C_ii = 1.0 + c.conf_easy * np.exp(-c.conf_gain * lu_ci + c.conf_jitter_log_sigma * rng_c.standard_normal(Zi.shape))
    C_ij = 1.0 + c.conf_easy * np.exp(-c.conf_gain * lu_cj + c.conf_jitter_log_sigma * rng_c.standard_normal(Zj.shape))
    # float32 like a network's output (and the prediction file), so a written scene reloads bit for bit
    C_ii, C_ij = C_ii.astype(np.float32), C_ij.astype(np.float32)
    Q_ii, Q_ij = _pair_q(gt, i, j, seed, c)
    D_ii = D_ij = None
    if c.descriptors:
        rng_d = _rng(seed, i, j, _S_DESC)
        D_ii = _noisy_descriptors(gt.descriptors(i), gt.view(i)["logu"], rng_d, c)
        D_ij = _noisy_descriptors(gt.descriptors(j), gt.view(j)["logu"], rng_d, c)
    pred = PairPrediction(i, j, X_ii, X_ij, C_ii, C_ij, Q_ii, Q_ij, D_ii, D_ij)
    truth = PairTruth(i, j, s, d_i.astype(np.float32), d_j.astype(np.float32), fly_i, fly_j, R_err, t_err,
                      lu_i.astype(np.float32), lu_j.astype(np.float32), bl_i, bl_j)
    return pred, truth


def _noisy_descriptors(D: np.ndarray, logu: np.ndarray, rng: np.random.Generator, c: SimulatorConfig):
    sig = (c.descriptor_noise_sigma * np.minimum(np.exp(np.clip(logu, -0.5, None)), 4.0)).astype(np.float32)
    # Uniform noise with the same std (4x cheaper to draw than normal; re-normalisation mixes it anyway).
    out = rng.random(D.shape, dtype=np.float32)
    out -= 0.5
    out *= (sig * np.float32(np.sqrt(12.0)))[..., None]
    out += D
    out /= np.sqrt(np.einsum("hwk,hwk->hw", out, out))[..., None]
    return out


def _simulate_matches(gt: _GroundTruth, i: int, j: int, c: SimulatorConfig, seed: int):
    scene = gt.scene
    vi, vj = scene.views[i], scene.views[j]
    H, W = vi.hw
    st = max(int(c.match_stride_px), 1)
    vs, us = np.mgrid[st // 2:H:st, st // 2:W:st]
    uv_i = np.stack([us.ravel(), vs.ravel()], 1).astype(np.float64)
    z_i = vi.depth[vs.ravel(), us.ravel()].astype(np.float64)
    uv_true, _, vis = _reproject(vi, vj, uv_i, z_i, c.visibility_rel_tol)
    uv_i, uv_true = uv_i[vis], uv_true[vis]
    n = len(uv_i)
    rng = _rng(seed, i, j, _S_MATCH)
    uv_j = uv_true + c.match_noise_px * rng.standard_normal((n, 2))
    out = rng.random(n) < c.outlier_share
    k = int(out.sum())
    mag = np.exp(rng.uniform(*np.log(c.outlier_px), k))
    ang = rng.uniform(0, 2 * np.pi, k)
    uv_j[out] = uv_true[out] + mag[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    uv_j[:, 0] = np.clip(uv_j[:, 0], 0, W - 1)
    uv_j[:, 1] = np.clip(uv_j[:, 1], 0, H - 1)
    Q_ii, Q_ij = _pair_q(gt, i, j, seed, c)
    conf = np.sqrt(sample_bilinear(Q_ii.astype(np.float64), uv_i) * sample_bilinear(Q_ij.astype(np.float64), uv_j))
    # Outliers: half keep the confidence of the true match (confidently wrong), the rest get a low one.
    conf_true = np.sqrt(sample_bilinear(Q_ii.astype(np.float64), uv_i[out])
                        * sample_bilinear(Q_ij.astype(np.float64), uv_true[out]))
    high = rng.random(k) < c.outlier_high_conf_share
    conf[out] = np.where(high, conf_true, conf_true * rng.uniform(0.05, 0.3, k))
    return Correspondences(i, j, uv_i, uv_j, conf), CorrespondenceTruth(uv_true, out)
