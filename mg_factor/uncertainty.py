"""Marginal uncertainty of every depth variable from the refinement's GTSAM graph (issue 4, item 2).

At the Stage II solution the Q- and Huber-weighted Gauss-Newton information ``H = J^T W J`` of the graph is
handed to GTSAM (the same ``HessianFactor`` graph the solver uses, without damping) and eliminated **once**
into a ``GaussianBayesNet`` ``R x = d``. The marginal covariances are then read off the Bayes net by the
sparse selected-inversion (Takahashi) recursion, in reverse elimination order: for a conditional
``R_f x_f + S_f x_P = d_f`` with parents P,

    Sigma_fP = -R_f^-1 S_f Sigma_PP,        Sigma_ff = R_f^-1 R_f^-T - Sigma_fP S_f^T R_f^-T,

which only needs covariance blocks inside cliques of the Bayes net, so the cost is that of one
elimination plus a pass over the cliques -- not one ``Marginals.marginalCovariance`` call per key. Without
free poses the per-pixel Stage II graph has no coupling at all, every conditional is parent-free and the
recursion is a batched triangular inverse.

Calibration (variance factor). The Q weights fix only the *relative* noise of the correspondences; the
absolute scale comes from the data as the a-posteriori variance factor of the weighted least-squares
problem at the solution, over the inliers of the Stage II Huber kernel (half-residuals with
``||r_k|| <= delta_2d``; outliers would inflate it by orders of magnitude):

    s0^2 = sum_inliers Q_k ||r_k||^2 / (m - n),

with ``m`` the number of inlier scalar residuals (2 per half) and ``n`` the number of unknowns.
Covariances are ``s0^2 H^-1``. A depth variable's sigma
along z is ``sqrt(Sigma_zz)``; along the viewing ray it is ``||K^-1 (u, v, 1)|| sigma_z`` (the ray has unit
z). With free poses the 3x3 world covariance of each pixel's point ``p = T (z d)`` is ``J Sigma J^T`` with
``J = [R d, -R [z d]x, R]`` over (z, pose of its view). Superpixel mode: sigma of the region's log-scale
times the pixel's depth. Pixels without a variable (or reverted as inconsistent) get sigma 0.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np

from mg_factor.errors import DegenerateError
from mg_factor.factors import linear
from mg_factor.factors.consistency import skew
from mg_factor.factors.linear import KeyLayout
from mg_factor.factors.solver import _remap, _terms_and_costs


@dataclass(frozen=True)
class UncertaintyConfig:
    """Marginal-uncertainty export."""

    calibrate: bool = True
    """Scale covariances by the residual-based variance factor s0^2 (default True); False uses s0 = 1,
    i.e. takes 1/sqrt(Q) pixels as the absolute reprojection noise."""
    min_information: float = 1e-12
    """Added to every diagonal of H before elimination so an unobserved direction stays finite (default 1e-12)."""


@dataclass(frozen=True)
class DepthUncertainty:
    """Per-view sigma maps (metres; 0 where no variable) and calibration figures.

    Attributes:
        sigma_depth: per view H x W standard deviation of z-depth, metres.
        sigma_ray: per view H x W standard deviation along the viewing ray, metres.
        variance_factor: s0^2 used (1.0 when not calibrated).
        dof: m - n of the variance factor.
        var_theta: (n_vars,) marginal variance of each variable (m^2, or log-scale^2), after scaling.
        cov_world: (n_vars, 3, 3) world covariance of each per-pixel variable's point when poses are free
            (None otherwise).
        seconds: wall time of linearise + eliminate + selected inversion.
    """

    sigma_depth: tuple
    sigma_ray: tuple
    variance_factor: float
    dof: int
    var_theta: np.ndarray
    cov_world: Optional[np.ndarray]
    seconds: float


def _information_graph(graph, theta, poses, min_information):
    """Undamped Stage II Gauss-Newton system at the solution as a GTSAM graph (+ variance-factor pieces)."""
    V = graph.vars
    terms, cost, _ = _terms_and_costs(graph, 2, theta, poses, True)
    comp = V.component if not V.log_scale else np.arange(V.n_vars)
    slot, n_slots = linear.pack(comp, graph.layout.dim)
    big = (not V.log_scale) and V.n_vars and np.bincount(comp).max() > graph.layout.dim
    layout = KeyLayout(n_slots, graph.layout.dim, graph.layout.n_poses, graph.layout.colamd or bool(big))
    system = linear.accumulate(_remap(terms, slot), layout)
    system = linear.damped(system, layout, np.zeros(n_slots), 0.0, min_diag=min_information)
    priors, _ = graph.pose_priors(poses)
    # robust variance factor from the Stage II half-residuals (the first term): whitened squared norms
    # Q ||r||^2 are s0^2 chi^2_2 for inliers, whose median is 2 ln 2 s0^2; m / (m - n) corrects for the fit
    t = terms[0]
    q = graph.obs.q
    q2 = np.r_[q, q]
    r2 = np.sum(t.lin.r ** 2, axis=1)
    ok = (t.weight > 0) & (r2 <= graph.delta_2d ** 2)          # inliers of the Huber kernel
    wr2 = q2[ok] * r2[ok]
    m = 2 * int(ok.sum())
    n = V.n_vars + (6 * len(priors) if graph.free_poses else 0)
    dof = m - n
    s02 = float(np.sum(wr2) / dof) if dof > 0 and len(wr2) else 1.0
    return linear.to_graph(system, layout, priors), layout, slot, s02, dof


def _selected_inverse(bn: gtsam.GaussianBayesNet, layout: KeyLayout):
    """Diagonal blocks (and pose cross blocks) of the covariance from a sequential Bayes net.

    Returns (diag per depth key (K, D, D), {(key, pose_key): block}, {pose_key: {pose_key: block}}).
    """
    n = bn.size()
    conds = [bn.at(i) for i in range(n)]
    K, D = layout.n_keys, layout.dim
    diag = np.zeros((K, D, D))
    parentless = all(len(c.keys()) == 1 for c in conds)
    if parentless:                                     # batched: Sigma = R^-1 R^-T
        keys = np.array([c.firstFrontalKey() for c in conds])
        R = np.stack([c.R() for c in conds])
        Ri = np.linalg.inv(R)
        cov = Ri @ np.swapaxes(Ri, 1, 2)
        depth = keys < K
        diag[keys[depth]] = cov[depth]
        return diag, {}, {}
    cov: dict = {}                                     # (k1, k2) -> block, for keys in a common clique
    for c in reversed(conds):
        keys = list(c.keys())
        f, P = keys[0], keys[1:]
        Ri = np.linalg.inv(c.R())
        if not P:
            cov[(f, f)] = Ri @ Ri.T
            continue
        S = c.S()
        dims = [cov[(p, p)].shape[0] for p in P]
        SPP = np.block([[cov[(p, q)] if (p, q) in cov else cov[(q, p)].T for q in P] for p in P])
        A = Ri @ S
        SfP = -A @ SPP
        cov[(f, f)] = Ri @ Ri.T - SfP @ A.T
        off = np.cumsum([0] + dims)
        for p, a, b in zip(P, off[:-1], off[1:]):
            cov[(f, p)] = SfP[:, a:b]
    for k in range(K):
        if (k, k) in cov:
            diag[k] = cov[(k, k)]
    return diag, cov, None


def depth_sigmas(result, config: UncertaintyConfig = UncertaintyConfig()) -> DepthUncertainty:
    """Marginal sigma of every depth variable of a ``RefineResult`` (see module docstring)."""
    graph, theta = result.graph, result.theta
    if graph is None or theta is None:
        raise DegenerateError("depth_sigmas: the RefineResult carries no graph (was it built by refine_depths?)")
    t0 = time.perf_counter()
    poses = list(result.T_world_cam_refined)
    V = graph.vars
    gfg, layout, slot, s02_data, dof = _information_graph(graph, theta, poses, config.min_information)
    bn = linear.eliminate(gfg, layout, graph.describe_key)
    diag, cov, _ = _selected_inverse(bn, layout)
    s02 = s02_data if config.calibrate else 1.0
    D = layout.dim
    var = np.einsum("kii->ki", diag).reshape(-1)[slot] * s02
    reverted = getattr(result, "reverted", None)
    cov_world = None
    if graph.free_poses and not V.log_scale:
        cov_world = np.zeros((V.n_vars, 3, 3))
        W = V.hw[1]
        for v in range(len(poses)):
            s = np.flatnonzero(V.view_of_var == v)
            if not len(s):
                continue
            pk = layout.pose_key(v)
            R = poses[v][:3, :3]
            pix = V.pix_of_var[s]
            uv = np.stack([pix % W, pix // W], 1).astype(float)
            K_ = graph.K[v]
            d = np.stack([(uv[:, 0] - K_[0, 2] - K_[0, 1] * (uv[:, 1] - K_[1, 2]) / K_[1, 1]) / K_[0, 0],
                          (uv[:, 1] - K_[1, 2]) / K_[1, 1], np.ones(len(s))], 1)
            J = np.zeros((len(s), 3, 7))
            J[:, :, 0] = d @ R.T
            J[:, :, 1:4] = -R @ skew(d * theta[s][:, None])
            J[:, :, 4:] = R
            Spp = cov[(pk, pk)]
            for n_, var_i in enumerate(s):
                k, o = divmod(int(slot[var_i]), D)
                C = np.zeros((7, 7))
                C[0, 0] = diag[k, o, o]
                C[0, 1:] = C[1:, 0] = cov[(k, pk)][o] if (k, pk) in cov else 0.0
                C[1:, 1:] = Spp
                cov_world[var_i] = J[n_] @ C @ J[n_].T * s02
    sd = np.sqrt(np.maximum(var, 0))
    if V.log_scale:
        scale_sig = V.var_maps(sd, 0.0)
        sig_z = [sm * z for sm, z in zip(scale_sig, V.depth_maps(theta))]
    else:
        if reverted is not None:
            sd = np.where(reverted, 0.0, sd)
        sig_z = V.var_maps(sd, 0.0)
    H, W = V.hw
    sig_r = []
    for v, sz in enumerate(sig_z):
        K_ = graph.K[v]
        from mg_factor.types import pixel_grid
        uv = pixel_grid(H, W).reshape(-1, 2)
        d = np.stack([(uv[:, 0] - K_[0, 2] - K_[0, 1] * (uv[:, 1] - K_[1, 2]) / K_[1, 1]) / K_[0, 0],
                      (uv[:, 1] - K_[1, 2]) / K_[1, 1], np.ones(len(uv))], 1)
        sig_r.append(sz * np.linalg.norm(d, axis=1).reshape(H, W))
    return DepthUncertainty(tuple(s.astype(np.float32) for s in sig_z), tuple(s.astype(np.float32) for s in sig_r),
                            float(s02), int(dof), var, cov_world, time.perf_counter() - t0)
