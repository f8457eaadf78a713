"""Stage 3 (paper §III-C): two-stage multi-view depth refinement as a GTSAM factor graph.

Stage I minimises the Q-weighted Huber 3D distance between the two back-projected points of every
correspondence (eq. 9), Stage II, started from Stage I's solution, the symmetric Q-weighted Huber
reprojection error (eq. 12). Depth variables are per matched pixel (``mode='pixel'``, the paper) or one
log-scale correction per superpixel of ``Z_tilde`` (``mode='superpixel'``); see ``mg_factor.factors``.

MAP data term (per-pixel mode, ``log_depth_prior``, default on): every depth variable also carries a robust
(Huber) unary factor toward the scaled network depth Z_tilde in log depth, with sigma(C_hat) fitted per scene
by robust regression of the data-only solution's log residuals on confidence (``factors.prior``). Stage I is
solved data-only first (it is convex in the depths with poses fixed), the model is fitted to it, then Stage I
continues with the prior and Stage II has it too. With free poses the prior enters Stage I only.

Coupling within a view (``coupling='grid'``, default with fixed poses; ``factors.coupling``): every view gets
a log-depth correction field c_v on a control grid (``grid_spacing_px``), the prior of each variable points
at Z_tilde exp(c_v(p)), and membrane smoothness plus a weak zero-mean prior hold the nodes. The matches of
all pixels of a view then inform one smooth field (the network's error is mostly smooth within a view), the
per-pixel variables are residuals around it, and sigma(C_hat) is refitted to the data-only residuals around
the field (``prior_refits``). Each LM step eliminates the depths onto the nodes in closed form and GTSAM
eliminates the node system (``factors.node_schur``). Dense depth: Z_tilde exp(c_v(p)) at every pixel, the
variable where one sits, and near consistent variables the edge-aware mean of their residuals around the
field on top (the error's short-range part, which a coarse field cannot hold). Stage II is off by default
(``n_2d``, chosen by measurement).

Solve path (chosen by measurement, ``bench/bench_refine.py``): each Levenberg-Marquardt iteration
linearises all correspondences in bulk with numpy, hands the Gauss-Newton system to GTSAM as
``HessianFactor``s, and GTSAM orders and eliminates it (``factors.linear``). The same factors exist as
``gtsam.CustomFactor``s (``factors.consistency``): they are the reference the tests compare against and
the naive baseline of the benchmark (``LevenbergMarquardtOptimizer`` over Python callbacks).
With ``pose_sigma`` set, Stage II is a bundle adjustment with pose priors: the depths are eliminated onto the
poses in closed form and GTSAM solves the pose system with the ``PriorFactorPose3``s (``factors.solver``).
The data cannot see a global similarity of the rig, so the refined poses sit in the similarity frame closest
to the input poses (measured: 1 cm / 1 deg noise on 5 views -> ~6.5 mm / ~0.3 deg, with the relative
geometry exact to < 0.1 mm; ``tests/test_pose_refine.py``).

Documented behaviour on degenerate input:
* a view with no correspondence keeps its depth unchanged (logged, ``stats['views_without_matches']``);
* a graph split into disconnected view groups is solved as it is, every group on its own (poses are fixed,
  or each group anchored by its pose priors); the groups are logged and listed in ``stats['view_groups']``;
* correspondences whose depth cannot be observed (parallax below ``min_parallax_px``, e.g. a pure rotation
  pair) are dropped before solving (``stats['dropped']['low_parallax']``);
* all weights zero (every Q = 0) -> ``DegenerateError``; nothing usable left -> ``DegenerateError``;
* a singular linear system (should not happen after the parallax test) -> ``DegenerateError`` naming the
  variable;
* a variable without information (no factor with non-zero weight: with the prior impossible; in the
  data-only graph e.g. every Stage II half behind a camera) is never padded: with a prior it is a
  ``DegenerateError`` naming it; in the data-only graph it is held, keeps Z_tilde and counts as reverted
  (``stats['no_information']``), and its sigma is that of an unrefined depth.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Callable, Optional, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mg_factor.errors import DegenerateError, InputError
from mg_factor.factors import solver as fsolver
from mg_factor.factors.consistency import stage2_linearize
from mg_factor.factors.coupling import CoupledLogDepthPrior, CorrectionGrid
from mg_factor.factors.node_schur import PatternCache
from mg_factor.factors.prior import LogDepthPrior, fit_confidence_sigma
from mg_factor.factors.variables import (PixelVariables, SuperpixelVariables, build_observations,
                                         region_labels)
from mg_factor.progress import Progress
from mg_factor.types import Correspondences, DepthMaps, Scene


@dataclass(frozen=True)
class RefineConfig:
    """Two-stage refinement (paper §III-C)."""

    mode: str = "pixel"
    """'pixel': one depth variable per matched pixel (paper); 'superpixel': one log-scale per region of Z_tilde.
    Default 'pixel': the only mode that meets the accuracy bars on both simulator presets; superpixel is about
    2x faster (``bench/bench_refine.py``: 1.03 s against 1.98 s on the 5-view demo scene)."""
    delta_3d_m: float = 0.01
    """Stage I Huber threshold on the 3D distance, metres (default 0.01). The paper's 0.3 is in MASt3R's
    normalised pointmap units; our depths are metric, and 1 cm is about 2-3x the typical inlier
    misalignment after scale recovery on tabletop scenes, so inliers stay quadratic while gross matches
    (several cm) are down-weighted."""
    kernel_3d: str = "huber"
    """Robust kernel of the Stage I 3D-consistency factors, with threshold ``delta_3d_m``: 'huber' (default,
    the paper's), 'cauchy' or 'geman_mcclure' (redescending; ``factors.robust.KERNELS``). Measured beside
    each other (``python bench/measure_estimator.py --families smooth pixel_noise heavy_tail flat_descriptors
    mixed --set 'refine.kernel_3d="cauchy"'``, seed 0), matched median mm Huber / Cauchy / Geman-McClure:
    smooth 0.284 / 0.280 / 0.277, pixel_noise 0.352 / 0.347 / 0.344, heavy_tail 0.378 / 0.370 / 0.364,
    flat_descriptors 0.840 / 0.813 / 0.784, mixed 1.304 / 1.301 / 1.303; fused Chamfer within 0.01 mm of
    each other, slightly worse for the redescending kernels where wrong matches abound (flat_descriptors
    2.092 / 2.093 / 2.101, mixed 2.471 / 2.476 / 2.482); share of matches beyond delta_3d 0.5-4.2 % (Huber)
    to 0.5-4.9 % (Geman-McClure); backend 2-4x longer with the non-convex kernels on flat_descriptors and
    mixed (more LM iterations). Huber stays the default: convex, as fast as any, and within 7 % of the
    best median everywhere."""
    delta_2d_px: float = 3.0
    """Stage II Huber threshold on each reprojection error, pixels (default 3.0, paper)."""
    n_3d: int = 100
    """Stage I maximum iterations (default 100, paper N_3D); stops earlier on convergence."""
    n_2d: int = 0
    """Stage II maximum iterations (paper N_2D = 100); stops earlier on convergence. Default 0, chosen by
    measurement (bench/measure_estimator.py, every family, seed 0, coupled graph): Stage II raised the
    matched-pixel median error on every family (e.g. smooth 0.29 -> 0.33 mm, mixed 1.25 -> 1.61 mm, with
    Stage I alone 0.28 / 1.30 after the revert step), because each reprojection half sees only its source
    depth and the pair's 3D link is lost. Its factors still give the noise model of the marginals
    (``mg_factor.uncertainty``). With free poses (``pose_sigma``) Stage II is the bundle adjustment that
    refines them, so there 0 means 100."""
    rel_cost_tol: float = 1e-3
    """Convergence: relative cost decrease of a variable group below this (unitless, default 1e-3). Measured on
    every simulator family (seed 0, 5 views, ``mg-factor demo --family F``) against 1e-4: matched-pixel medians
    within 0.0004 mm of each other, fused Chamfer within 0.001 mm, 2-sigma coverage within 0.0002, with 17
    instead of 60 Stage I iterations on the demo scene (most of them the slow tail of a few data-only
    tracks); 1e-2 moved the medians by up to 0.0013 mm and Chamfer by up to 0.003 mm. Earlier, 1e-4 had given
    the same depth errors as 1e-5 to 0.01 mm in half the iterations."""
    rel_step_tol: float = 1e-5
    """Convergence: largest step of a group below this, relative depth (default 1e-5)."""
    lambda_initial: float = 1e-4
    """Initial Levenberg-Marquardt damping (relative to the Hessian diagonal, default 1e-4)."""
    pose_sigma: Optional[tuple] = None
    """None (default): poses fixed, no pose variables (costs nothing). (rot_rad, trans_m): every
    T_world_cam becomes a gtsam.Pose3 variable with a PriorFactorPose3 of these sigmas, refined jointly in
    Stage II (Stage I keeps the poses fixed). The priors alone fix the global frame and scale (the gauge)."""
    min_parallax_px: float = 0.5
    """Drop a correspondence when a 10 % change of its depth moves its reprojection by less than this
    (pixels, default 0.5): its depth is unobservable (pure rotation / far point)."""
    revert_inconsistent: bool = True
    """Per-pixel mode: after Stage II, a pixel none of whose reprojection errors is below delta_2d_px
    (all its matches violate the epipolar geometry) keeps its initial depth (default True)."""
    propagate_px: int = 4
    """Per-pixel mode: pixels without a variable within this distance (pixels, disc of radius + 0.5) of
    consistent variables of their view get the variables' log correction log(Z*/Z_tilde) -- with coupling,
    their residual around the correction field, added to the field -- averaged with
    edge-aware weights (:func:`neighbour_average`), so Z* is dense around a strided matcher's grid
    (default 4 = the matcher's stride; 0 = off: such pixels keep Z_tilde). The correction is smooth within
    a surface (it removes the network's smooth distortion), so this carries the refinement to the pixels
    in between; averaging over ~10-20 variables also keeps their per-pixel noise out of it."""
    propagate_sigma_px: float = 3.0
    """Spatial Gaussian sigma of the propagation weights, pixels (default 3)."""
    propagate_edge_rel: float = 0.01
    """Edge-awareness of the propagation: a variable's weight at a pixel falls as
    exp(-(log Z_tilde(pixel) - log Z_tilde(variable))^2 / (2 x this^2)) (unitless, default 0.01 = 1 %
    depth difference, ~5 mm at 0.5 m), so corrections do not cross depth discontinuities and flying
    pixels (depths between two surfaces) receive none."""
    superpixel_method: str = "slic"
    """'slic' (skimage SLIC on the RGB image) or 'grid' (square cells), default 'slic'."""
    n_superpixels: int = 600
    """Target number of regions per view (default 600; ~245 px each at 512x288)."""
    slic_compactness: float = 10.0
    """SLIC compactness (skimage units, default 10)."""
    slic_downsample: int = 2
    """SLIC runs on the image subsampled by this factor, labels upsampled (default 2: ~4x faster)."""
    log_scale_prior_sigma: float = 0.1
    """Superpixel mode: sigma of a zero-mean Gaussian prior on each log-scale (default 0.1 ~ 10 % depth);
    keeps regions with few matches well posed and barely biases the others."""
    log_depth_prior: bool = True
    """Per-pixel mode: every depth variable gets the robust unary factor toward Z_tilde in log depth, with
    sigma(C_hat) fitted per scene (``factors.prior``; default True). False: the paper's data-only graph
    (each depth is the triangulation of its own matches)."""
    prior_huber_k: float = 2.0
    """Huber threshold of the log-depth prior, in sigmas of the fitted model (default 2: flying pixels and
    local bias beyond 2 sigma have linear, not quadratic, pull)."""
    prior_sigma_floor_rel: float = 2e-4
    """Smallest prior sigma, relative depth (default 2e-4 = 0.1 mm at 0.5 m): keeps a near-perfect
    front end from freezing the depths."""
    coupling: str = "grid"
    """Per-pixel mode with the log-depth prior and fixed poses: 'grid' (default) adds a per-view log-depth
    correction field on a coarse control grid (``factors.coupling``): the prior of each variable points at
    Z_tilde exp(c_v(p)), membrane smoothness couples the nodes, and dense depth and sigma of every pixel come
    from the estimate; 'none': no coupling, unmatched pixels get propagated corrections (``propagate_*``).
    With free poses the grid is not used (the Stage II bundle adjustment eliminates one depth per block)."""
    grid_spacing_px: float = 32.0
    """Node spacing of the correction field, pixels (default 32: ~17 x 10 nodes at 512x288)."""
    grid_smooth_sigma: float = 0.005
    """Sigma of the difference of neighbouring nodes, log depth per node step (default 0.005 = 0.5 % per
    32 px: loose for the network's low-frequency distortion, tight enough to pool many pixels)."""
    grid_node_sigma: float = 0.2
    """Sigma of the zero-mean prior on each node, log depth (default 0.2: only matters without matches)."""
    prior_refits: int = 1
    """With coupling: times the prior's sigma(C_hat) is refitted to the data-only residuals around the
    estimated field and Stage I re-solved (variance-component iteration; default 1)."""
    refit_pass_iterations: int = 1
    """With coupling and ``prior_refits`` > 0: LM iterations of each coupled pass that only provides the field
    for the next refit (default 1); the last pass runs to convergence (``n_3d``). The refit needs the field,
    not its last digits, and the problem is nearly quadratic around the data-only solution, so one
    Gauss-Newton step gets it (see the README's backend speed paragraph for the measurement)."""
    chord_steps: bool = True
    """Coupled graph and data-only pass: after an accepted LM step, try a step on that step's factored system
    with the new gradient (``factors.solver.LMSettings.chord_steps``); False: every step linearises and
    factors anew. Measured by ``bench/bench_refine.py`` (``ratio_vs_no_chord_steps``)."""
    key_dim: int = 16
    """Per-pixel mode: scalar depth variables packed per GTSAM key (default 16, measured fastest)."""
    solver: str = "gtsam"
    """'gtsam' (default): GTSAM eliminates the MAP graphs' systems (the coupled graph's node system after the
    closed-form elimination of the depths, the uncoupled graph's block factors); the data-only pass, whose
    tracks are independent, is solved per track in closed form (``factors.solver._track_step``). 'scipy'
    (benchmark reference): SuperLU for the data-only and uncoupled systems; on the coupled graph the same
    closed-form depth elimination with SciPy's dense Cholesky for the node system
    (``factors.node_schur.SOLVERS``)."""

    def __post_init__(self):
        if self.mode not in ("pixel", "superpixel"):
            raise InputError(f"RefineConfig: field 'mode' is {self.mode!r}, expected 'pixel' or 'superpixel'")
        for name in ("delta_3d_m", "delta_2d_px", "rel_cost_tol", "rel_step_tol", "lambda_initial",
                     "prior_huber_k", "prior_sigma_floor_rel"):
            if not getattr(self, name) > 0:
                raise InputError(f"RefineConfig: field '{name}' must be > 0, got {getattr(self, name)}")
        if self.n_3d < 0 or self.n_2d < 0:
            raise InputError("RefineConfig: fields 'n_3d' and 'n_2d' must be >= 0")
        if self.pose_sigma is not None:
            if len(self.pose_sigma) != 2 or not all(s > 0 for s in self.pose_sigma):
                raise InputError(f"RefineConfig: field 'pose_sigma' must be (rot_rad > 0, trans_m > 0), "
                                 f"got {self.pose_sigma}")
        if self.propagate_px < 0 or not self.propagate_sigma_px > 0 or not self.propagate_edge_rel > 0:
            raise InputError("RefineConfig: 'propagate_px' must be >= 0, 'propagate_sigma_px' and "
                             "'propagate_edge_rel' > 0")
        if self.kernel_3d not in ("huber", "cauchy", "geman_mcclure"):
            raise InputError(f"RefineConfig: field 'kernel_3d' is {self.kernel_3d!r}, expected 'huber', 'cauchy' "
                             "or 'geman_mcclure'")
        if self.coupling not in ("grid", "none"):
            raise InputError(f"RefineConfig: field 'coupling' is {self.coupling!r}, expected 'grid' or 'none'")
        for name in ("grid_spacing_px", "grid_smooth_sigma", "grid_node_sigma"):
            if not getattr(self, name) > 0:
                raise InputError(f"RefineConfig: field '{name}' must be > 0, got {getattr(self, name)}")
        if self.prior_refits < 0:
            raise InputError("RefineConfig: field 'prior_refits' must be >= 0")
        if self.refit_pass_iterations < 1:
            raise InputError("RefineConfig: field 'refit_pass_iterations' must be >= 1")
        if self.solver not in ("gtsam", "scipy"):
            raise InputError(f"RefineConfig: field 'solver' is {self.solver!r}, expected 'gtsam' or 'scipy'")


@dataclass(frozen=True)
class RefineResult:
    """Refinement output.

    Attributes:
        depth_stage1: depth after Stage I (metres; pixels without a variable keep Z_tilde).
        depth_refined: Z* after Stage II.
        T_world_cam_refined: poses after refinement (the input poses when they are fixed).
        stats: iterations / costs / timings per stage, reprojection errors (px) and 3D distances (mm)
            before and after each stage, numbers of variables and factors, dropped correspondences.
        graph: the final refinement graph (for ``mg_factor.uncertainty.depth_sigmas``).
        theta: final variable values (depth in m, or log-scale).
        reverted: (n_vars,) bool, per-pixel variables reset to Z_tilde as inconsistent (None otherwise).
        propagation: ``Propagation``: pixels without a variable that received a propagated correction
            (``RefineConfig.propagate_*``); None when off. ``mg_factor.uncertainty`` gives them a sigma.
        field: ``FieldEstimate`` with coupling (``RefineConfig.coupling='grid'``), else None.
    """

    depth_stage1: DepthMaps
    depth_refined: DepthMaps
    T_world_cam_refined: tuple
    stats: dict
    graph: object = field(default=None, repr=False, compare=False)
    theta: Optional[np.ndarray] = field(default=None, repr=False, compare=False)
    reverted: Optional[np.ndarray] = field(default=None, repr=False, compare=False)
    propagation: Optional["Propagation"] = field(default=None, repr=False, compare=False)
    field: Optional["FieldEstimate"] = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class FieldEstimate:
    """The per-view correction field of the coupled graph (``factors.coupling``).

    Attributes:
        grid: the ``CorrectionGrid`` (node indices in ``RefineResult.theta``).
        correction: per view H x W c_v(p) at the solution (log depth).
        prior_sigma: per view H x W sigma(C_hat(p)) of the fitted prior model (log depth): a pixel's own
            deviation from the corrected network depth Z_tilde exp(c_v(p)).
        model: the fitted ``factors.prior.ConfidenceSigmaModel``.
        data_residual: (n_vars,) log theta_data - log Z_tilde - c_v(p) of the data-only Stage I solution (each
            variable the triangulation of its matches) around the final field: held-out evidence of a pixel's
            deviation from the field, for the predictive sigmas (``mg_factor.uncertainty.predictive_scale``).
    """

    grid: object
    correction: tuple
    prior_sigma: tuple
    model: object = None
    data_residual: Optional[np.ndarray] = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class Propagation:
    """Where ``refine_depths`` propagated corrections to pixels without a variable (``RefineConfig.propagate_*``).

    Attributes:
        radius_px, sigma_px, edge_rel: the settings used.
        mask: per view H x W bool, pixels whose Z* is ``Z_tilde exp(c_bar)`` with ``c_bar`` the weighted
            mean log correction of nearby consistent variables.
        concentration: per view H x W float32, ``sum w^2 / (sum w)^2`` of those weights (1 = one variable
            decides, 1/n for n equal weights; 0 outside ``mask``): the variance share of the weighted mean.
        sources: (n_vars,) bool, the variables whose corrections were propagated (not reverted, every
            reprojection error within delta_2d_px).
        averages: coupled graph, per view the ``neighbour_average`` of the sources' residuals around the
            field at the returned estimate (reused by the uncertainty's leave-one-out calibration); else None.
    """

    radius_px: int
    sigma_px: float
    edge_rel: float
    mask: tuple
    concentration: tuple
    sources: np.ndarray = field(default=None, repr=False, compare=False)
    averages: Optional[tuple] = field(default=None, repr=False, compare=False)


def neighbour_average(V, values: np.ndarray, keep: np.ndarray, radius_px: int, sigma_px: float,
                      edge_rel: float) -> list:
    """Edge-aware normalised convolution of per-variable ``values`` (n_vars, k) onto nearby pixels.

    Every kept per-pixel variable spreads to the pixels of its view within ``radius_px + 0.5`` (disc)
    with weight ``exp(-|offset|^2 / (2 sigma_px^2) - (log Z_tilde(pixel) - log Z_tilde(var))^2 / (2 edge_rel^2))``.
    Returns per view (sum of weights (H*W,), weighted mean of each value (H*W, k), sum of squared weights
    (H*W,)); the means are 0 where no weight arrives. Compiled loops over variables x offsets in a padded image
    (no bounds tests; ``mg_factor.kernels.edge_aware_exponents`` / ``edge_aware_scatter``): the same weights and
    sums bit for bit as the NumPy gathers and ``bincount``s they replaced, 2-3x faster.
    """
    from mg_factor.kernels import edge_aware_exponents, edge_aware_scatter
    H, W = V.hw
    R = int(radius_px)
    Hp, Wp = H + 2 * R, W + 2 * R
    values = np.asarray(values, np.float64).reshape(V.n_vars, -1)
    k = values.shape[1]
    dy, dx = np.mgrid[-R:R + 1, -R:R + 1]
    disc = (dx * dx + dy * dy) <= (R + 0.5) ** 2
    dy, dx = dy[disc], dx[disc]
    off = (dy * Wp + dx).astype(np.int64)
    spatial = -(dx * dx + dy * dy) / (2.0 * sigma_px ** 2)
    a_edge = np.float32(1.0 / (2.0 * edge_rel ** 2))
    out = []
    for v, Z in enumerate(V.init_depth):
        Lp = np.zeros((Hp, Wp), np.float32)
        Lp[R:R + H, R:R + W] = np.log(np.maximum(Z, 1e-12))
        Lp = Lp.reshape(-1)
        s = np.flatnonzero((V.view_of_var == v) & keep)
        px = V.pix_of_var[s]
        src = ((px // W + R) * Wp + px % W + R).astype(np.int64)
        w = np.empty(len(src) * len(off))
        edge_aware_exponents(Lp, src, off, spatial, a_edge, w)
        wsum, w2, num = np.zeros(Hp * Wp), np.zeros(Hp * Wp), np.zeros((Hp * Wp, k))
        np.exp(w, out=w)
        edge_aware_scatter(src, off, w, np.ascontiguousarray(values[s]), wsum, w2, num)
        means = np.zeros((Hp * Wp, k))
        nz = wsum > 0
        means[nz] = num[nz] / wsum[nz, None]
        crop = lambda a: a.reshape(Hp, Wp, *a.shape[1:])[R:R + H, R:R + W].reshape(H * W, *a.shape[1:])
        out.append((crop(wsum), crop(means), crop(w2)))
    return out


MIN_PROPAGATION_WEIGHT = 0.05
"""A pixel takes a propagated correction only when the weights reaching it sum to at least this."""


def propagated_depth(V, theta: np.ndarray, sources: Optional[np.ndarray], radius_px: int, sigma_px: float,
                     edge_rel: float):
    """Z* maps with the log correction of the ``sources`` variables (bool (n_vars,), None = all) propagated
    to pixels without a variable. Returns (depth maps, ``Propagation``)."""
    keep = np.ones(V.n_vars, bool) if sources is None else np.asarray(sources, bool)
    corr = np.log(np.maximum(theta, 1e-12) / np.maximum(V.theta0, 1e-12))
    maps = V.depth_maps(theta)
    masks, conc = [], []
    for v, (wsum, means, w2) in enumerate(neighbour_average(V, corr, keep, radius_px, sigma_px, edge_rel)):
        has_var = np.zeros(wsum.shape, bool)
        has_var[V.pix_of_var[V.view_of_var == v]] = True
        z0 = V.init_depth[v].reshape(-1)
        m = (wsum >= MIN_PROPAGATION_WEIGHT) & ~has_var & (z0 > 0)
        d = maps[v].reshape(-1)
        d[m] = z0[m] * np.exp(means[m, 0])
        cc = np.zeros(wsum.shape, np.float32)
        cc[m] = w2[m] / wsum[m] ** 2
        masks.append(m.reshape(V.hw))
        conc.append(cc.reshape(V.hw))
    return maps, Propagation(int(radius_px), float(sigma_px), float(edge_rel), tuple(masks), tuple(conc), keep)


def _propagate_residual(V, maps, resid, sources, config: RefineConfig) -> "Propagation":
    """Coupled graph: multiply ``maps`` (in place) by exp of the edge-aware mean residual of nearby ``sources``
    at pixels without a variable (``neighbour_average``); returns where (``Propagation``)."""
    masks, conc = [], []
    averages = neighbour_average(V, resid, sources, config.propagate_px, config.propagate_sigma_px,
                                 config.propagate_edge_rel)
    for v, (wsum, means, w2) in enumerate(averages):
        has_var = np.zeros(wsum.shape, bool)
        has_var[V.pix_of_var[V.view_of_var == v]] = True
        d = maps[v].reshape(-1)
        m = (wsum >= MIN_PROPAGATION_WEIGHT) & ~has_var & (d > 0)
        d[m] *= np.exp(means[m, 0])
        cc = np.zeros(wsum.shape, np.float32)
        cc[m] = w2[m] / wsum[m] ** 2
        masks.append(m.reshape(V.hw))
        conc.append(cc.reshape(V.hw))
    return Propagation(int(config.propagate_px), float(config.propagate_sigma_px), float(config.propagate_edge_rel),
                       tuple(masks), tuple(conc), np.asarray(sources, bool), tuple(averages))


def _view_groups(n: int, obs) -> list[list[int]]:
    if not len(obs):
        return [[v] for v in range(n)]
    g = sp.coo_matrix((np.ones(len(obs.pairs)), ([p[0] for p in obs.pairs], [p[1] for p in obs.pairs])),
                      shape=(n, n))
    k, lab = connected_components(g, directed=False)
    return [sorted(np.flatnonzero(lab == c).tolist()) for c in range(k)]


def _parallax_ok(scene, depth, obs, min_px: float) -> np.ndarray:
    """Both halves must move >= min_px for a 10 % depth change (linearised at Z_tilde)."""
    ok = np.ones(len(obs), bool)
    for i, j, sl in obs.pairs:
        for s, t, pix, d, x in ((i, j, obs.pix_a, obs.ray_a, obs.uv_b), (j, i, obs.pix_b, obs.ray_b, obs.uv_a)):
            z = depth[s].reshape(-1)[pix[sl]].astype(np.float64)
            lin, zt = stage2_linearize(z, np.ones_like(z), d[sl], scene.views[s].T_world_cam, scene.views[t].K,
                                       scene.views[t].T_world_cam, x[sl])
            move = np.linalg.norm(lin.J_theta[:, :, 0], axis=1) * 0.1 * z
            ok[sl] &= (move >= min_px) & (zt > 0)
    return ok


def _fit_depth_prior(V, theta_data, conf_maps, config: RefineConfig, field_at_vars=None):
    """``LogDepthPrior`` of every variable with sigma(C_hat) fitted (``factors.prior.fit_confidence_sigma``)
    to the log residual of the data-only solution at variables with two or more matches (around the
    correction field ``field_at_vars`` (n_vars,) when given)."""
    conf = V._gather([np.asarray(c, np.float64) for c in conf_maps])
    n_obs = np.bincount(np.r_[V.var_a, V.var_b], minlength=V.n_vars)
    resid = np.log(np.maximum(theta_data, 1e-9) / V.theta0)
    if field_at_vars is not None:
        resid = resid - field_at_vars
    use = (n_obs >= 2) & (theta_data > 0)
    if use.sum() < 20:
        use = theta_data > 0
    model = fit_confidence_sigma(resid[use], conf[use], floor=config.prior_sigma_floor_rel)
    return LogDepthPrior(np.log(V.theta0), model.sigma(conf), config.prior_huber_k), model


def _dense_depth(V, field_maps, theta) -> list:
    """Coupled graph: Z_tilde exp(c_v(p)) at every pixel (``field_maps``: c_v), the variable's value where one
    sits."""
    n = V.n_vars
    maps = [z0 * np.exp(c) for z0, c in zip(V.init_depth, field_maps)]
    for v in range(len(maps)):
        s = V.view_of_var == v
        maps[v].reshape(-1)[V.pix_of_var[s]] = theta[:n][s]
    return maps


def _unit_variances(graph, theta, poses) -> tuple[float, float]:
    """Unit variances s0^2 of the Q-weighted data terms at the data-only Stage I solution: Stage I (m^2, over
    3 M - n residual dof) and Stage II (px^2, 2 x 2M - n), from the Huber inliers (variance components: the
    prior is put in the same units, ``factors.prior.LogDepthPrior.scale``)."""
    n = graph.vars.n_vars
    t1, _, e1 = graph.stage1(theta, poses, jac=False)
    q1 = graph.obs.q
    in1 = e1 <= graph.delta_3d
    s1 = float(np.sum(q1[in1] * e1[in1] ** 2) / max(3 * in1.sum() - n, 1))
    t2, _, e2 = graph.stage2(theta, poses, jac=False)
    q2 = np.r_[q1, q1]
    in2 = (e2 <= graph.delta_2d) & (t2.weight > 0)
    s2 = float(np.sum(q2[in2] * e2[in2] ** 2) / max(2 * in2.sum() - n, 1))
    return max(s1, 1e-16), max(s2, 1e-12)


@dataclass(frozen=True)
class _Errors:
    """Errors at one estimate: reprojection error per Stage II half (px), 3D distance per correspondence (m),
    Stage II cost per half (Q x Huber, px^2), and the estimate they were evaluated at."""

    e2: np.ndarray
    e3: np.ndarray
    cost2: np.ndarray
    theta: np.ndarray

    @property
    def summary(self) -> dict:
        e2, e3 = self.e2, self.e3
        return {"reproj_median_px": float(np.median(e2)), "reproj_mean_px": float(np.mean(np.minimum(e2, 1e3))),
                "dist3d_median_mm": float(np.median(e3) * 1e3)}


def _errors(graph, theta, poses, previous: Optional[_Errors] = None) -> _Errors:
    """``_Errors`` at (theta, poses). With ``previous`` (at the same poses), only the rows that see a
    per-pixel variable whose value changed are evaluated again (the revert step changes a few hundred); every
    row is computed on its own, so the result is the same as a full evaluation."""
    if previous is None:
        _, cost2, e2 = graph.stage2(theta, poses, jac=False)
        _, _, e3 = graph.stage1(theta, poses, jac=False)
        return _Errors(e2, e3, cost2, theta.copy())
    V = graph.vars
    changed = theta[:V.n_vars] != previous.theta[:V.n_vars]
    if not np.array_equal(theta[V.n_vars:], previous.theta[V.n_vars:]):
        raise ValueError("_errors: only per-pixel variables may change against the previous evaluation")
    rows = changed[V.var_a] | changed[V.var_b]
    rows2 = np.r_[changed[V.var_a], changed[V.var_b]]
    e2, e3, cost2 = previous.e2.copy(), previous.e3.copy(), previous.cost2.copy()
    if rows.any():
        # the halves and correspondences come back in row order (rows are sorted by pair)
        _, c2, e2_rows = graph.stage2(theta, poses, jac=False, rows=rows2)
        e2[rows2], cost2[rows2] = e2_rows, c2
        e3[rows] = graph.stage1(theta, poses, jac=False, rows=rows)[2]
    return _Errors(e2, e3, cost2, theta.copy())


def build_graph(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences], config: RefineConfig,
                progress: Optional[Progress] = None):
    """Deduplicate, filter and parameterise: (RefinementGraph, stats dict). Raises on unusable input."""
    progress = progress or Progress(quiet=True)
    if len(depth) != len(scene):
        raise InputError(f"refine: depth has {len(depth)} views, scene '{scene.name}' has {len(scene)}")
    for k, d in enumerate(depth.depth):
        if d.shape != scene.hw:
            raise InputError(f"refine: depth of view '{scene.views[k].name}' is {d.shape}, images are {scene.hw}")
    stats: dict = {"mode": config.mode, "dropped": {}}
    obs, info = build_observations(scene, depth.depth, matches)
    stats["dropped"].update(info)
    stats["n_correspondences_in"] = obs.n_in
    if obs.n_in == 0:
        raise DegenerateError(f"refine: scene '{scene.name}' has no correspondences")
    if len(obs) and not np.any(obs.q > 0):
        raise DegenerateError(f"refine: all {len(obs)} correspondences have confidence Q = 0, so every factor "
                              "weight (Q x Huber weight) is zero; nothing constrains the depths")
    keep = _parallax_ok(scene, depth.depth, obs, config.min_parallax_px) & (obs.q > 0)
    stats["dropped"]["low_parallax_or_zero_q"] = int(np.sum(~keep))
    if not keep.all():
        obs = obs.subset(keep, scene)
    if len(obs) == 0:
        raise DegenerateError(f"refine: scene '{scene.name}': no correspondence left after deduplication and the "
                              f"parallax test ({stats['dropped']}); depth is unobservable (pure rotation?)")
    stats["n_correspondences"] = len(obs)
    seen = set(obs.view_a.tolist()) | set(obs.view_b.tolist())
    stats["views_without_matches"] = [scene.views[v].name for v in range(len(scene)) if v not in seen]
    if stats["views_without_matches"]:
        progress.log(f"refine: views without correspondences keep their depth: {stats['views_without_matches']}")
    groups = _view_groups(len(scene), obs)
    groups = [g for g in groups if any(v in seen for v in g)]
    stats["view_groups"] = [[scene.views[v].name for v in g] for g in groups]
    if len(groups) > 1:
        progress.log(f"refine: the correspondence graph splits into {len(groups)} view groups "
                     f"{stats['view_groups']}; each is refined on its own")
    if config.mode == "pixel":
        variables = PixelVariables(scene, depth.depth, obs)
    else:
        labels = [region_labels(v.rgb, config.superpixel_method, config.n_superpixels, config.slic_compactness,
                                config.slic_downsample) for v in scene.views]
        variables = SuperpixelVariables(scene, depth.depth, obs, labels)
    graph = fsolver.RefinementGraph(scene, obs, variables, config.delta_3d_m, config.delta_2d_px,
                                    config.pose_sigma, config.log_scale_prior_sigma, config.key_dim,
                                    config.kernel_3d)
    stats["n_variables"] = int(variables.n_vars)
    stats["n_components"] = int(variables.n_components)
    stats["n_pose_variables"] = len(scene) if config.pose_sigma is not None else 0
    stats["n_factors"] = {"stage1": len(obs), "stage2": 2 * len(obs)}
    return graph, stats


def refine_depths(scene: Scene, depth: DepthMaps, matches: Sequence[Correspondences], config: RefineConfig = RefineConfig(),
                  progress: Optional[Progress] = None,
                  on_estimate: Optional[Callable[[object, np.ndarray, tuple], None]] = None) -> RefineResult:
    """Two-stage refinement of the scaled depth ``depth`` (Z_tilde) with tau_Q-filtered ``matches``.

    ``matches`` may hold pairs i < j only or both orders; they are canonicalised and deduplicated.
    ``on_estimate(graph, theta, T_world_cam)`` is called once the estimate is final (what the result will
    carry), before the dense depth maps and the propagation are built from it: the pipeline starts the
    marginals there, on a second thread.
    """
    progress = progress or Progress(quiet=True)
    t0 = time.perf_counter()
    graph, stats = build_graph(scene, depth, matches, config, progress)
    timings = {"setup": time.perf_counter() - t0}
    V = graph.vars
    poses = [T.copy() for T in graph.poses0]
    theta = V.theta0.copy()
    settings1 = fsolver.LMSettings(config.n_3d, config.rel_cost_tol, config.rel_step_tol, config.lambda_initial,
                                   chord_steps=config.chord_steps)
    n_2d = config.n_2d if (config.n_2d > 0 or config.pose_sigma is None) else 100
    settings2 = fsolver.LMSettings(n_2d, config.rel_cost_tol, config.rel_step_tol, config.lambda_initial,
                                   chord_steps=config.chord_steps)
    # Stage I always holds the poses fixed: with free poses a 3D-distance objective is minimised by
    # shrinking the rig (a scale bias); poses are refined in Stage II, whose reprojection error is a BA.
    graph1 = graph if not graph.free_poses else fsolver.RefinementGraph(
        scene, graph.obs, V, config.delta_3d_m, config.delta_2d_px, None, config.log_scale_prior_sigma, config.key_dim,
        config.kernel_3d)
    coupled = (config.mode == "pixel" and config.log_depth_prior and config.coupling == "grid"
               and not graph.free_poses)
    grid, field_est, patterns = None, None, PatternCache()   # one cache for every coupled pass
    if coupled:
        grid = CorrectionGrid(len(scene), scene.hw, config.grid_spacing_px, V.n_vars,
                              config.grid_smooth_sigma, config.grid_node_sigma)
        idx, w = grid.weights(V.view_of_var, V.pix_of_var)
        cprior = CoupledLogDepthPrior(np.log(V.theta0), np.ones(V.n_vars), config.prior_huber_k, idx, w)
    # Read-only on the graph, beside the data-only pass: the errors at the start (only reported) and the
    # sparsity patterns of the coupled steps and of the marginals (they depend on which variables the terms
    # touch, not on their values)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mg-factor-summary") as bg:
        before = bg.submit(_errors, graph, theta.copy(), [T.copy() for T in poses])
        if coupled:
            for stage in (1, 2):
                graph.with_coupling(grid, cprior).prepare_pattern(stage, poses, bg)
        theta1, poses1, rep1 = fsolver.levenberg_marquardt(graph1, 1, theta, poses, settings1, V.component,
                                                           config.solver)
    stats["before"] = before.result().summary
    if config.mode == "pixel" and config.log_depth_prior:
        # MAP with the front end's depth: sigma(C_hat) is fitted to the data-only solution (every variable
        # the triangulation of its matches), then Stage I continues with the prior, and Stage II has it too.
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mg-factor-unit-variances") as bg:
            units = bg.submit(_unit_variances, graph, theta1, poses1)    # read-only, beside the fit
            prior, model = _fit_depth_prior(V, theta1, depth.conf, config)
            s1, s2 = units.result()
        stats["prior_model"] = {**model.as_dict(), "s0_stage1_m": float(np.sqrt(s1)), "s0_stage2_px": float(np.sqrt(s2))}
        passes = []
        if coupled:
            # Coupling within a view: the prior points at Z_tilde exp(c_v(p)) with a smooth field c_v per view
            # (factors.coupling); after each solve sigma(C_hat) is refitted to the data-only residuals
            # around the field (the pixel's own deviation from it), then Stage I is solved again.
            cprior = cprior.with_sigma(prior.sigma)
            theta_data = theta1
            theta1 = np.r_[theta1, np.zeros(grid.n_nodes)]
            for refit in range(1 + config.prior_refits):
                if refit:
                    prior, model = _fit_depth_prior(V, theta_data, depth.conf, config,
                                                    grid.field(theta1, V.view_of_var, V.pix_of_var))
                    cprior = cprior.with_sigma(prior.sigma)
                graph1 = graph1.with_coupling(grid, cprior.scaled(s1))
                last = refit == config.prior_refits
                settings = settings1 if last else replace(settings1, max_iterations=min(
                    settings1.max_iterations, config.refit_pass_iterations))
                passes.append(fsolver.levenberg_marquardt(graph1, 1, theta1, poses1, settings, None, config.solver,
                                                          patterns=patterns))
                theta1, poses1 = passes[-1][0], passes[-1][1]
            graph = graph.with_coupling(grid, cprior.scaled(s2))
            stats["prior_model"].update({"refitted": model.as_dict(), "grid_nodes": int(grid.n_nodes),
                                         "grid_spacing_px": float(config.grid_spacing_px)})
        else:
            graph1 = graph1.with_depth_prior(prior.scaled(s1))
            if not graph.free_poses:
                graph = graph.with_depth_prior(prior.scaled(s2))
            # With free poses Stage II is a bundle adjustment whose scale and rigid gauge only the pose priors
            # should fix; the depth prior (scaled with the uncertain poses' triangulation) would pull that
            # gauge (measured: translation errors up to 13 mm instead of < 10 mm), so it enters Stage I only.
            passes.append(fsolver.levenberg_marquardt(graph1, 1, theta1, poses1, settings1, V.component,
                                                      config.solver))
            theta1, poses1 = passes[-1][0], passes[-1][1]
        for _, _, rep1b in passes:
            rep1.iterations += rep1b.iterations
            rep1.cost_final, rep1.seconds = rep1b.cost_final, rep1.seconds + rep1b.seconds
            rep1.seconds_linear_solve += rep1b.seconds_linear_solve
            rep1.chord_steps += rep1b.chord_steps
    errors1 = _errors(graph, theta1, poses1)
    stats["after_stage1"] = errors1.summary
    progress.log(f"refine stage I: {rep1.iterations} iterations, cost {rep1.cost_initial:.4g} -> {rep1.cost_final:.4g}")
    theta2, poses2, rep2 = fsolver.levenberg_marquardt(graph, 2, theta1, poses1, settings2,
                                                       np.arange(V.n_vars), config.solver, stage_cost=errors1.cost2)
    progress.log(f"refine stage II: {rep2.iterations} iterations, cost {rep2.cost_initial:.4g} -> {rep2.cost_final:.4g}")
    n_reverted, reverted, worst, field2 = 0, None, None, None
    if config.mode == "pixel" and not graph.has_prior:
        # data-only graph: a variable that no Stage II half with non-zero weight sees has no estimate
        # (documented skip): it keeps Z_tilde and counts as reverted
        t2, _, _ = graph.stage2(theta2, poses2, jac=False)
        seen = np.bincount(np.r_[V.var_a, V.var_b], t2.weight > 0, minlength=V.n_vars) > 0
        stats["no_information"] = int(np.sum(~seen))
        if not seen.all():
            theta2 = np.where(seen, theta2, V.theta0)
            reverted = ~seen
    same_poses = all(np.array_equal(a, b) for a, b in zip(poses2, poses1))
    if config.mode == "pixel" and (config.revert_inconsistent or config.propagate_px > 0):
        same = same_poses and np.array_equal(theta2, theta1)
        # Stage II off (the default): its errors are those computed for the Stage I summary
        e2 = errors1.e2 if same else graph.stage2(theta2, poses2, jac=False)[2]
        worst = np.zeros(V.n_vars)
        np.maximum.at(worst, np.r_[V.var_a, V.var_b], e2)
    if config.mode == "pixel" and config.revert_inconsistent:
        best = np.full(V.n_vars, np.inf)
        np.minimum.at(best, np.r_[V.var_a, V.var_b], e2)
        bad = best > config.delta_2d_px
        if reverted is not None:
            bad |= reverted
        # a variable none of whose matches agrees keeps the front end's depth: with coupling the corrected
        # one, Z_tilde exp(c_v(p)), which is what its unmatched neighbours get
        field2 = None if grid is None else grid.field(theta2, V.view_of_var, V.pix_of_var)   # c_v at the variables
        back = V.theta0 if grid is None else V.theta0 * np.exp(field2)
        theta2 = theta2.copy()
        theta2[:V.n_vars] = np.where(bad, back, theta2[:V.n_vars])
        n_reverted = int(bad.sum())
        reverted = bad
    errors2 = _errors(graph, theta2, poses2, errors1 if same_poses and
                      np.array_equal(theta2[V.n_vars:], theta1[V.n_vars:]) else None)
    stats["after_stage2"], e3 = errors2.summary, errors2.e3
    # matches the 3D kernel treats as outliers at the estimate: 3D distance beyond its threshold
    stats["outlier_share_3d"] = float(np.mean(e3 > config.delta_3d_m)) if len(e3) else 0.0
    stats["kernel_3d"] = config.kernel_3d
    stats["n_reverted_inconsistent"] = n_reverted
    poses_out = tuple(np.asarray(T) for T in poses2)
    if on_estimate is not None:
        on_estimate(graph, theta2, poses_out)
    timings.update(stage1=rep1.seconds, stage2=rep2.seconds, linear_solve=rep1.seconds_linear_solve + rep2.seconds_linear_solve)
    timings["total"] = time.perf_counter() - t0
    stats["stage1"], stats["stage2"] = rep1.as_dict(), rep2.as_dict()
    stats["iterations"] = {"stage1": rep1.iterations, "stage2": rep2.iterations}
    stats["final_cost"] = {"stage1": rep1.cost_final, "stage2": rep2.cost_final}
    stats["timings_s"] = timings
    conf = depth.conf
    propagation = None
    if grid is not None:
        corr1 = grid.field_maps(theta1)
        d1 = DepthMaps(tuple(np.maximum(d, 0) for d in _dense_depth(V, corr1, theta1)), conf)
        # Stage II off (the default) and the revert leave the nodes where Stage I put them
        same_nodes = np.array_equal(theta1[V.n_vars:], theta2[V.n_vars:])
        corr2 = corr1 if same_nodes else grid.field_maps(theta2)
        maps2 = _dense_depth(V, corr2, theta2)
        # the revert changed no node, so the field computed for it holds
        field_at_vars = field2 if field2 is not None else grid.field(theta2, V.view_of_var, V.pix_of_var)
        data_res = np.log(np.maximum(theta_data, 1e-12) / V.theta0) - field_at_vars
        field_est = FieldEstimate(grid, tuple(corr2),
                                  tuple(model.sigma(np.asarray(c, np.float64)) for c in conf), model, data_res)
        if config.propagate_px > 0:
            # The network's error also has a short-range part the coarse field cannot hold (measured: the
            # log-depth error of neighbouring pixels correlates at 0.44 at 1 px and 0.19 at 4 px on
            # pixel_noise): near consistent variables, the pixel's residual around the field is predicted by
            # the edge-aware mean of theirs (log theta - log Z_tilde - c_v), on top of the field.
            t = time.perf_counter()
            sources = worst <= config.delta_2d_px
            if reverted is not None:
                sources &= ~reverted
            resid = np.log(np.maximum(theta2[:V.n_vars], 1e-12) / V.theta0) - field_at_vars
            propagation = _propagate_residual(V, maps2, resid, sources, config)
            stats["n_propagated"] = int(sum(int(m.sum()) for m in propagation.mask))
            timings["propagation"] = time.perf_counter() - t
        d2 = DepthMaps(tuple(np.maximum(d, 0) for d in maps2), conf)
        return RefineResult(d1, d2, poses_out, stats, graph, theta2, reverted, propagation, field_est)
    d1 = DepthMaps(tuple(np.maximum(d, 0) for d in V.depth_maps(theta1)), conf)
    if config.mode == "pixel" and config.propagate_px > 0:
        t = time.perf_counter()
        # sources: variables all of whose matches are Huber inliers (an outlier match that the kernel only
        # down-weighted leaves its variable's correction unreliable)
        sources = worst <= config.delta_2d_px
        if reverted is not None:
            sources &= ~reverted
        maps2, propagation = propagated_depth(V, theta2, sources, config.propagate_px, config.propagate_sigma_px,
                                              config.propagate_edge_rel)
        stats["n_propagated"] = int(sum(int(m.sum()) for m in propagation.mask))
        timings["propagation"] = time.perf_counter() - t
    else:
        maps2 = V.depth_maps(theta2)
    d2 = DepthMaps(tuple(np.maximum(d, 0) for d in maps2), conf)
    return RefineResult(d1, d2, poses_out, stats, graph, theta2, reverted, propagation)
