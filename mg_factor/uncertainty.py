"""Marginal uncertainty of every depth variable from the refinement's GTSAM graph (issue 4, item 2).

**Elimination and selected inversion.** At the Stage II solution the Q- and Huber-weighted Gauss-Newton
information ``H = J^T W J`` of the graph is handed to GTSAM (the same ``HessianFactor`` graph the solver
uses, without damping) and eliminated **once** into a ``GaussianBayesNet`` ``R x = d``. The marginal
covariances are read off the Bayes net by the sparse selected-inversion (Takahashi) recursion, in reverse
elimination order: for a conditional ``R_f x_f + S_f x_P = d_f`` with parents P,

    Sigma_fP = -R_f^-1 S_f Sigma_PP,        Sigma_ff = R_f^-1 R_f^-T - Sigma_fP S_f^T R_f^-T,

which only needs covariance blocks inside cliques of the Bayes net: one elimination plus a pass over the
cliques, not one ``Marginals.marginalCovariance`` call per key. Without free poses the per-pixel Stage II
graph has no coupling at all, every conditional is parent-free and the recursion is a batched inverse.

**Noise model of a Stage II half** (source endpoint ``x_s`` with depth variable, target endpoint ``x_t``):
``r = pi_t(T_t^-1 T_s P_s(x_s)) - x_t``. *Both* endpoints are measured pixel positions with the same
noise ``sigma_px^2 / Q`` per axis (Q fixes the relative noise, as in the refinement's weights). The target's
noise enters ``r`` directly; the source's enters through the point it defines,
``P_s(x) = theta (1 + g . (x - c) / Z_tilde(c)) K^-1 (x, 1)`` (``g`` = gradient of the smoothed initial depth,
``c`` the pixel centre: the parameterisation of ``factors.variables``), i.e. through the local homography
``A = d r / d x_s``. So (``endpoint_noise=True``)

    Cov(r) = s0^2 Sigma,    Sigma = (I + A A^T) / Q.

The ``A A^T`` term is what makes a matched pixel on a surface seen obliquely (large ``|A|``) uncertain: its
measured position slides along the surface and that becomes depth error. Measured on the demo scene
(seed 2), a variable model without it covers 0.95 of the errors at 2 sigma on fronto-parallel surfaces but
only 0.66 on steep ones; with it both are near 0.95.

**Sandwich.** The refinement weights each half by ``w = Q x Huber weight`` (not by ``Sigma^-1``), so the
covariance of its estimate is the sandwich ``H^-1 (J^T W Sigma W J) H^-1``. Per variable i (Stage II halves
k of that variable) this is ``s0^2 [H^-1]_ii f_i`` with ``f_i = sum_k w_k^2 J_k^T Sigma_k J_k / sum_k w_k J_k^T J_k``
(plus the log-scale prior in superpixel mode), exact when the variables are decoupled (poses fixed) and a
per-variable correction of the selected inverse when poses are free.

**Variance factor s0^2** (``calibrate=True``): from the data, over Stage II halves that are inliers. Under the
model, a half's normalised squared residual ``t_k = r_k^T Sigma_k^-1 r_k`` at the solution has expectation
``s0^2 c_k`` with the exact redundancy of the linearised estimator

    c_k = 2 - 2 w_k J_k^T J_k / S_i + (J_k^T Sigma_k^-1 J_k) N_i / S_i^2,   S_i = sum w J^T J, N_i = sum w^2 J^T Sigma J,

(``sum_k c_k`` = m - n for ``Sigma = I / Q``, ``w = Q``). ``s0^2 = sum t_k / sum c_k`` over the halves that pass the
Huber threshold and ``t_k <= s0^2 chi2_{c_k}(variance_rejection_level)`` (iterated from the Huber inliers), so
outliers do not inflate it; ``dof`` reports ``sum c_k`` over them.

**Local variance factor.** A variable whose own halves are inconsistent with s0^2 (outlier matches that the
Huber kernel only down-weights, pixels at depth discontinuities) fails the test
``T_i = sum_k t_k / s0^2 > chi2_{C_i}(outlier_test_level)``, ``C_i = sum_k c_k``; its variance is then scaled by
``T_i / C_i`` (its own a-posteriori variance factor, as in data snooping). Variables that pass keep s0^2.

**Reverted pixels** (per-pixel mode: every reprojection error above delta_2d, so the refinement kept the
unrefined depth ``Z_tilde``) get the uncertainty of ``Z_tilde``: the local root-mean-square of the relative
correction ``log(Z* / Z_tilde)`` of the non-reverted variables of the same view (Gaussian window of
``reverted_window_px``), times their depth -- the expected error of an unrefined depth there. The same
holds for pixels within the propagation radius that received no correction (they keep ``Z_tilde`` too).

**Coupled graph** (``RefineResult.field``, the default): the depths are eliminated onto the correction-field
nodes in closed form (``factors.node_schur``): ``Var(d_i) = [A^-1]_ii + x_i^T Sigma_cc x_i`` with ``[A^-1]_ii``
from the per-pixel block's closed-form inverse (diagonal: unary terms) and ``Sigma_cc`` from GTSAM's Bayes net
of the node system, then the sandwich / variance factors as below. Every pixel without a variable gets the
predictive sigma ``Z sqrt(s0^2 Var(c_v(p)) + (k sigma(C_hat(p)))^2)``, with k calibrated by leave-one-out on
the variables' data-only residuals (``predictive_scale``; for a propagated pixel k grows with the
concentration of the weights that predict it); edge pixels that no nearby variable supports get
at least half the spread of the nearby variable depths (``_coupled_sigma``).

**Propagated pixels** (uncoupled graph; ``refine.Propagation``: pixels between the matcher's grid that received the
edge-aware mean correction of nearby consistent variables) keep the per-pixel noise of ``Z_tilde`` and
inherit a share of their neighbours' errors; see ``_propagated_sigma`` for the decomposition.

Measured on ``mg-factor demo`` (dense matcher, seeds 0-4; fused points, ``metrics`` of the report):
2-sigma coverage 0.92-0.94 (smooth preset) and 0.94-0.96 (pixel_noise), Spearman(sigma, error) 0.5-0.6;
before (``Sigma = I / Q``, one global s0^2 from the Huber inliers, sigma 0 for reverted pixels) 0.82-0.88
and ~0.3 on the simulator's ground-truth matches.

Outputs: a depth variable's sigma along z is ``sqrt(Var)``; along the viewing ray it is
``||K^-1 (u, v, 1)|| sigma_z`` (the ray has unit z). With free poses the 3x3 world covariance of each pixel's
point ``p = T (z d)`` is ``J Sigma J^T`` with ``J = [R d, -R [z d]x, R]`` over (z, pose of its view). Superpixel
mode: sigma of the region's log-scale times the pixel's depth. Pixels without a variable get sigma 0.
"""
from __future__ import annotations

import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Optional

import cv2
import gtsam
import numpy as np
from scipy.stats import chi2

from mg_factor.errors import DegenerateError, InputError
from mg_factor.factors import linear
from mg_factor.factors.consistency import skew
from mg_factor.factors.linear import KeyLayout
from mg_factor.factors.solver import _remap, _terms_and_costs
from mg_factor.factors.variables import MAX_SUBPIXEL_OFFSET_REL
from mg_factor.geometry import pixel_rays
from mg_factor.types import pixel_grid


@dataclass(frozen=True)
class UncertaintyConfig:
    """Marginal-uncertainty export (see the module docstring for the model)."""

    calibrate: bool = True
    """Scale covariances by the residual-based variance factor s0^2 (default True); False uses s0 = 1,
    i.e. takes 1/sqrt(Q) pixels as the absolute noise of each endpoint."""
    endpoint_noise: bool = True
    """Model the noise of the source endpoint of each Stage II half (Sigma = (I + A A^T) / Q; default True).
    False: only the target endpoint is noisy (Sigma = I / Q, the refinement's own weighting)."""
    variance_rejection_level: float = 0.999
    """s0^2 uses halves whose normalised residual is below this chi^2 quantile (default 0.999)."""
    outlier_test_level: float = 0.99
    """Per-variable chi^2 test level; a variable that fails it carries its own variance factor (default 0.99;
    1.0 disables the test)."""
    reverted_window_px: float = 8.0
    """Gaussian window (sigma, pixels) of the local unrefined-error estimate for reverted pixels (default 8)."""
    min_information: float = 1e-12
    """Added to every diagonal of H before elimination so an unobserved direction stays finite (default 1e-12)."""

    def __post_init__(self):
        for name in ("variance_rejection_level", "outlier_test_level"):
            if not 0.5 < getattr(self, name) <= 1.0:
                raise InputError(f"UncertaintyConfig: field '{name}' must be in (0.5, 1], got {getattr(self, name)}")
        for name in ("reverted_window_px",):
            if not getattr(self, name) > 0:
                raise InputError(f"UncertaintyConfig: field '{name}' must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class DepthUncertainty:
    """Per-view sigma maps (metres; 0 where no variable) and calibration figures.

    Attributes:
        sigma_depth: per view H x W standard deviation of z-depth, metres.
        sigma_ray: per view H x W standard deviation along the viewing ray, metres.
        variance_factor: s0^2 used (1.0 when not calibrated).
        dof: redundancy sum c_k of the halves s0^2 was estimated from (rounded).
        var_theta: (n_vars,) marginal variance of each variable (m^2, or log-scale^2), after all scaling.
        cov_world: (n_vars, 3, 3) world covariance of each per-pixel variable's point when poses are free
            (None otherwise).
        seconds: wall time of linearise + eliminate + selected inversion + calibration.
        local_factor: (n_vars,) per-variable variance factor relative to s0^2 (1 = passed the chi^2 test).
        n_reverted: number of reverted variables (sigma from the local unrefined error).
    """

    sigma_depth: tuple
    sigma_ray: tuple
    variance_factor: float
    dof: int
    var_theta: np.ndarray
    cov_world: Optional[np.ndarray]
    seconds: float
    local_factor: Optional[np.ndarray] = None
    n_reverted: int = 0


# --------------------------------------------------------------------------- information graph
def _information_graph(graph, theta, poses, min_information, terms=None):
    """Undamped Stage II Gauss-Newton system at the solution as a GTSAM graph.

    Returns (graph, layout, slot of each variable, s0^2 of the plain Q-weighted model, its dof m - n); the
    calibrated variance factor of ``depth_sigmas`` comes from ``_calibration`` instead.
    """
    V = graph.vars
    if terms is None:
        terms, _, _ = _terms_and_costs(graph, 2, theta, poses, True)
    comp = graph.pack_components()
    slot, n_slots, n_last = graph.pack(np.arange(graph.n_state))
    big = (not V.log_scale) and V.n_vars and np.bincount(comp).max() > graph.layout.dim
    layout = KeyLayout(n_slots, graph.layout.dim, graph.layout.n_poses, graph.layout.colamd or bool(big),
                       n_last)
    var_at = np.full(n_slots, -1, np.int64)
    var_at[slot] = np.arange(graph.n_state)
    # data-only graph (no unary prior): refine_depths reverted the variables without information; they are
    # held here (their sigma is the unrefined depth's, ``_reverted_sigma``)
    system = linear.accumulate(_remap(terms, slot), layout, slot, lambda sl: graph.describe_var(int(var_at[sl])),
                               None if graph.has_prior else [])
    system = linear.damped(system, layout, np.zeros(n_slots), 0.0, min_diag=min_information)
    priors, _ = graph.pose_priors(poses)
    t = terms[0]
    q2 = np.r_[graph.obs.q, graph.obs.q]
    r2 = np.sum(t.lin.r ** 2, axis=1)
    ok = (t.weight > 0) & (r2 <= graph.delta_2d ** 2)
    m = 2 * int(ok.sum())
    n = V.n_vars + (6 * len(priors) if graph.free_poses else 0)
    dof = m - n
    s02 = float(np.sum(q2[ok] * r2[ok]) / dof) if dof > 0 and ok.any() else 1.0
    return linear.to_graph(system, layout, priors), layout, slot, s02, dof


def _batched_inverse_upper(R: np.ndarray) -> np.ndarray:
    """Inverse of a batch of upper-triangular matrices (B, D, D) by vectorised back substitution
    (several times faster than ``np.linalg.inv`` for GTSAM's 16 x 16 R blocks); LU for anything else."""
    B, D, _ = R.shape
    off = R.copy()
    np.einsum("bii->bi", off)[:] = 0.0
    if not np.any(off):                       # decoupled variables (per-pixel Stage II): diagonal R
        X = np.zeros_like(R)
        np.einsum("bii->bi", X)[:] = 1.0 / np.einsum("bii->bi", R)
        return X
    if np.any(np.tril(R, -1)):
        return np.linalg.inv(R)
    X = np.zeros_like(R)
    inv_diag = 1.0 / np.einsum("bii->bi", R)
    for i in range(D - 1, -1, -1):
        row = -(R[:, i:i + 1, i + 1:] @ X[:, i + 1:, :])[:, 0, :]
        row[:, i] += 1.0
        X[:, i, :] = row * inv_diag[:, i:i + 1]
    return X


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
        Ri = _batched_inverse_upper(R)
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


# --------------------------------------------------------------------------- noise model of the halves
def _depth_gradients(depth: np.ndarray):
    """(d Z / du, d Z / dv) of the smoothed initial depth: the same maps ``factors.variables`` uses for the
    sub-pixel offsets (5 x 5 Gaussian, sigma 1 px, then central differences)."""
    Z = cv2.GaussianBlur(np.asarray(depth, np.float32), (5, 5), 1.0)
    return (cv2.Sobel(Z, cv2.CV_32F, 1, 0, ksize=1, scale=0.5).astype(np.float64).reshape(-1),
            cv2.Sobel(Z, cv2.CV_32F, 0, 1, ksize=1, scale=0.5).astype(np.float64).reshape(-1))


def _half_noise(graph, theta, poses, endpoint_noise: bool) -> np.ndarray:
    """Sigma (n_halves, 2, 2) of every Stage II half in the order of ``graph.stage2`` (a->b halves by pair,
    then b->a): (I + A A^T) / Q with A = d r / d x_s (see module docstring); I / Q without endpoint noise."""
    o, V = graph.obs, graph.vars
    M = len(o)
    q2 = np.r_[o.q, o.q]
    Sig = np.zeros((2 * M, 2, 2))
    Sig[:, 0, 0] = Sig[:, 1, 1] = 1.0
    if endpoint_noise and M:
        if V.log_scale:
            # z0 is taken at the rounded pixel, constant inside it: the source endpoint enters only through
            # its ray
            _half_noise_numpy(graph, theta, poses, Sig)
        else:
            from mg_factor.kernels import half_endpoint_noise
            views = np.unique(np.r_[o.view_a, o.view_b])
            n_views = len(V.init_depth)
            z0 = np.zeros((n_views, V.hw[0] * V.hw[1]))
            gu, gv = np.zeros_like(z0), np.zeros_like(z0)
            for v in views:
                z0[v] = np.asarray(V.init_depth[v], np.float64).reshape(-1)
                gu[v], gv[v] = _depth_gradients(V.init_depth[v])
            th = np.ascontiguousarray(theta, np.float64)
            f64 = lambda x: np.ascontiguousarray(x, np.float64)       # noqa: E731
            for direction in (0, 1):
                side = ((o.uv_a, o.pix_a, o.ray_a, V.var_a, V.off_a) if direction == 0 else
                        (o.uv_b, o.pix_b, o.ray_b, V.var_b, V.off_b))
                for i, j, sl in o.pairs:
                    s_, t_ = (i, j) if direction == 0 else (j, i)
                    uv, pix, ray, var, off = (x[sl] for x in side)
                    half_endpoint_noise(f64(uv), np.ascontiguousarray(pix, np.int64), f64(ray),
                                        np.ascontiguousarray(var, np.int64), f64(off), th, z0, gu, gv, int(s_),
                                        f64(graph.K[s_]), f64(graph.K[t_]), f64(poses[s_]), f64(poses[t_]),
                                        int(V.hw[1]), MAX_SUBPIXEL_OFFSET_REL,
                                        Sig[direction * M + sl.start: direction * M + sl.stop])
    return Sig / q2[:, None, None]


def _half_noise_numpy(graph, theta, poses, Sig: np.ndarray) -> None:
    """Sig += A A^T for log-scale variables (no slope term: the endpoint enters through its ray only)."""
    o, V = graph.obs, graph.vars
    M = len(o)
    for direction in (0, 1):
        for i, j, sl in o.pairs:
            ix = np.arange(sl.start, sl.stop)
            if direction == 0:
                s_, t_, d, var, z0 = i, j, o.ray_a[ix], V.var_a[ix], V.z0_a[ix]
            else:
                s_, t_, d, var, z0 = j, i, o.ray_b[ix], V.var_b[ix], V.z0_b[ix]
            z = V.depth(theta, var, z0)[0]
            Ks, Kt = graph.K[s_], graph.K[t_]
            Ts, Tt = poses[s_], poses[t_]
            Mr = Tt[:3, :3].T @ Ts[:3, :3]
            q = d @ Mr.T                                            # d p_t / d z
            p_t = q * z[:, None] + (Ts[:3, 3] - Tt[:3, 3]) @ Tt[:3, :3]
            Z = np.where(np.abs(p_t[:, 2]) < 1e-9, 1e-9, p_t[:, 2])
            fx, sk, fy = Kt[0, 0], Kt[0, 1], Kt[1, 1]
            pa, pb = (fx * p_t[:, 0] + sk * p_t[:, 1]) / Z, fy * p_t[:, 1] / Z
            mu = Mr @ np.array([1.0 / Ks[0, 0], 0.0, 0.0])
            mv = Mr @ np.array([-Ks[0, 1] / (Ks[0, 0] * Ks[1, 1]), 1.0 / Ks[1, 1], 0.0])
            cols = []
            for m_ in (mu, mv):                                     # d p_t / d x_s = z M K^-1 e
                w_ = z[:, None] * m_
                cols.append(((fx * w_[:, 0] + sk * w_[:, 1] - pa * w_[:, 2]) / Z,
                             (fy * w_[:, 1] - pb * w_[:, 2]) / Z))
            (a00, a10), (a01, a11) = cols                          # A = d r / d x_s (2 x 2)
            h = direction * M + ix
            Sig[h, 0, 0] += a00 * a00 + a01 * a01
            Sig[h, 1, 1] += a10 * a10 + a11 * a11
            Sig[h, 0, 1] += a00 * a10 + a01 * a11
            Sig[h, 1, 0] = Sig[h, 0, 1]


def _chi2_quantile(level: float, dof: np.ndarray) -> np.ndarray:
    """chi^2 quantile for (fractional) degrees of freedom, evaluated on a 0.01 grid of dof (fast): once per
    grid value present, found by counting (the grid value k / 100 is the float np.round(dof, 2) gives)."""
    d = np.maximum(np.round(dof, 2), 0.01)
    if not len(d):
        return np.zeros(0)
    k = np.rint(d * 100).astype(np.int64)
    if k.max() > 10 ** 6:                       # a huge dof: no table
        u, inv = np.unique(d, return_inverse=True)
        return chi2.ppf(level, u)[inv.reshape(-1)]
    ks = np.flatnonzero(np.bincount(k))
    table = np.zeros(ks[-1] + 1)
    table[ks] = chi2.ppf(level, ks / 100)
    return table[k]


def _quadratic_2x2(a: np.ndarray, S: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a_n^T S_n b_n for (n, 2) a, b and (n, 2, 2) S, by components (np.einsum over 2 x 2 blocks took 40 ms
    per call for the 620k halves at 9 views)."""
    a0, a1, b0, b1 = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    return a0 * (S[:, 0, 0] * b0 + S[:, 0, 1] * b1) + a1 * (S[:, 1, 0] * b0 + S[:, 1, 1] * b1)


def _calibration(graph, term, prior_term, Sig, config: UncertaintyConfig):
    """Sandwich factor f_i, variance factor s0^2, its dof, local factors F_i (see module docstring)."""
    V = graph.vars
    n = V.n_vars
    J = term.lin.J_theta[:, :, 0]
    r, w, var = term.lin.r, term.weight, term.var[:, 0]
    live = w > 0
    JJ = np.einsum("ni,ni->n", J, J)
    JSJ = _quadratic_2x2(J, Sig, J)
    S = np.bincount(var, w * JJ, minlength=n)
    N = np.bincount(var, w * w * JSJ, minlength=n)
    if prior_term is not None:                     # unary priors: whitened (Sigma = 1), Huber weight w
        pv = prior_term.var[:, 0]
        pw, pj2 = prior_term.weight, prior_term.lin.J_theta[:, 0, 0] ** 2
        S = S + np.bincount(pv, pw * pj2, minlength=n)
        N = N + np.bincount(pv, pw * pw * pj2, minlength=n)
    det = Sig[:, 0, 0] * Sig[:, 1, 1] - Sig[:, 0, 1] * Sig[:, 1, 0]
    Sinv = np.empty_like(Sig)                       # symmetric 2 x 2: closed form
    Sinv[:, 0, 0], Sinv[:, 1, 1] = Sig[:, 1, 1] / det, Sig[:, 0, 0] / det
    Sinv[:, 0, 1] = Sinv[:, 1, 0] = -Sig[:, 0, 1] / det
    t = _quadratic_2x2(r, Sinv, r)
    Sv, Nv = np.maximum(S[var], 1e-300), N[var]
    c = 2.0 - 2.0 * w * JJ / Sv + _quadratic_2x2(J, Sinv, J) * Nv / Sv ** 2
    c = np.clip(c, 0.0, 2.0)
    f = np.where(S > 0, N / np.maximum(S, 1e-300), 1.0)
    if not config.calibrate:
        return f, 1.0, 0, np.ones(n)
    inl = live & (np.linalg.norm(r, axis=1) <= graph.delta_2d) & (c > 1e-6)
    s02 = float(t[inl].sum() / c[inl].sum()) if inl.any() and c[inl].sum() > 0 else 1.0
    q_rej = _chi2_quantile(config.variance_rejection_level, c)
    sel = inl
    for _ in range(3):
        sel = inl & (t <= s02 * q_rej)
        if not sel.any():
            break
        s02 = float(t[sel].sum() / c[sel].sum())
    dof = int(round(float(c[sel].sum())))
    F = np.ones(n)
    if config.outlier_test_level < 1.0:
        T = np.bincount(var[live], t[live], minlength=n) / s02
        C = np.bincount(var[live], c[live], minlength=n)
        has = C > 1e-3
        bad = has & (T > _chi2_quantile(config.outlier_test_level, C))
        F[bad] = T[bad] / C[bad]
    return f, s02, dof, F


def _unrefined_rel_error(V, theta, reverted, window_px: float) -> list:
    """Per view (H*W,) expected relative error of the unrefined depth Z_tilde: the local root-mean-square of
    the relative corrections log(Z*/Z_tilde) of the consistent variables (Gaussian window), or the view's
    RMS where the window holds (almost) none."""
    H, W = V.hw
    c = np.log(np.maximum(theta, 1e-12) / np.maximum(V.theta0, 1e-12))
    out = []
    for v in range(len(V.init_depth)):
        ok = (V.view_of_var == v) & ~reverted
        if not ok.any():
            out.append(None)
            continue
        num = np.zeros(H * W, np.float32)
        den = np.zeros(H * W, np.float32)
        num[V.pix_of_var[ok]] = c[ok] ** 2
        den[V.pix_of_var[ok]] = 1.0
        nb = cv2.GaussianBlur(num.reshape(H, W), (0, 0), window_px).reshape(-1)
        db = cv2.GaussianBlur(den.reshape(H, W), (0, 0), window_px).reshape(-1)
        glob = float(np.mean(c[ok] ** 2))
        out.append(np.sqrt(np.where(db > 1e-3, nb / np.maximum(db, 1e-12), glob)))
    return out


def _reverted_sigma(V, rel_err, reverted) -> np.ndarray:
    """z-sigma of reverted variables (they keep Z_tilde): the local unrefined error times their depth."""
    idx = np.flatnonzero(reverted)
    out = np.zeros(len(idx))
    for v in range(len(V.init_depth)):
        rv = V.view_of_var[idx] == v
        if not rv.any():
            continue
        if rel_err[v] is None:
            raise DegenerateError(f"depth_sigmas: every variable of view {v} was reverted; its unrefined error "
                                  "cannot be estimated")
        out[rv] = rel_err[v][V.pix_of_var[idx[rv]]] * V.theta0[idx[rv]]
    return out


def _unpropagated_sigma(V, rel_err, propagation, sig_z) -> None:
    """Pixels within the propagation radius of a variable that got no correction (no consistent neighbour on
    their surface, e.g. at a depth edge) keep Z_tilde: they get the local unrefined error, in place."""
    H, W = V.hw
    R = propagation.radius_px
    kernel = np.ones((2 * R + 1, 2 * R + 1), np.uint8)
    for v in range(len(V.init_depth)):
        if rel_err[v] is None:
            continue
        has = np.zeros(H * W, np.uint8)
        has[V.pix_of_var[V.view_of_var == v]] = 1
        near = cv2.dilate(has.reshape(H, W), kernel).reshape(-1).astype(bool)
        m = near & ~has.astype(bool) & ~np.asarray(propagation.mask[v], bool).reshape(-1)
        z0 = V.init_depth[v].reshape(-1)
        m &= z0 > 0
        sig_z[v].reshape(-1)[m] = rel_err[v][m] * z0[m]


def _propagated_sigma(V, theta, sd, reverted, propagation, depth_maps, sig_z) -> None:
    """Sigma of pixels that received a propagated correction (``refine.Propagation``), in place.

    Such a pixel's depth is ``Z_tilde(p) exp(c_bar)``, ``c_bar`` the weighted mean log correction ``c`` of its
    source neighbours. Around its local mean, ``c`` of a neighbour is ``-n + eps``: the per-pixel noise
    ``n`` of ``Z_tilde`` (which the pixel keeps: a smooth correction cannot remove it) plus the neighbour's
    refined error ``eps`` (relative variance known, mean ``v_eps``). So the pixel's relative variance is
    ``var(n) + conc var(c)`` with ``var(n) = max(var(c) - v_eps, 0)`` and ``conc = sum w^2 / (sum w)^2`` (the
    variance share of a weighted mean). ``var(c)`` and ``v_eps`` are pooled over the source variables in a
    Gaussian window of sigma = the propagation radius, the neighbourhood the correction came from; ``var(c)``
    also grows where the window mixes surfaces (depth edges), which is where propagation is least reliable.
    """
    pool_px = float(max(propagation.radius_px, 1))
    keep = ~reverted if getattr(propagation, "sources", None) is None else np.asarray(propagation.sources, bool)
    c = np.log(np.maximum(theta, 1e-12) / np.maximum(V.theta0, 1e-12))
    rel2 = (sd / np.maximum(theta, 1e-12)) ** 2
    H, W = V.hw
    for v in range(len(V.init_depth)):
        m = np.asarray(propagation.mask[v], bool).reshape(-1)
        if not m.any():
            continue
        s = np.flatnonzero((V.view_of_var == v) & keep)
        planes = np.zeros((4, H * W), np.float32)
        planes[0, V.pix_of_var[s]] = 1.0
        planes[1, V.pix_of_var[s]] = c[s]
        planes[2, V.pix_of_var[s]] = c[s] ** 2
        planes[3, V.pix_of_var[s]] = rel2[s]
        b = [cv2.GaussianBlur(p_.reshape(H, W), (0, 0), pool_px).reshape(-1)[m].astype(np.float64) for p_ in planes]
        den = np.maximum(b[0], 1e-12)
        mc, mc2, mr2 = b[1] / den, b[2] / den, b[3] / den
        var_c = np.maximum(mc2 - mc * mc, 0.0)
        conc = np.asarray(propagation.concentration[v], np.float64).reshape(-1)[m]
        # var_c = var(n) + var(eps): Z_tilde's own noise n (which the pixel keeps) plus the neighbours'
        # refined errors eps (known: mr2), which enter the weighted mean only with weight conc
        var_n = np.maximum(var_c - mr2, 0.0)
        rel = np.sqrt(var_n + conc * var_c)
        sig_z[v].reshape(-1)[m] = rel * np.asarray(depth_maps[v], np.float64).reshape(-1)[m]


def _field_variance_maps(grid, Sig_cc: np.ndarray) -> list:
    """Per view H x W marginal variance of the correction c_v(p) = w(p)^T c_cell (unit s0^2): the 4 x 4
    covariance of each grid cell's nodes from the node covariance, then the quadratic form per pixel."""
    from mg_factor.factors.coupling import bilinear
    sh = grid.shape
    H, W = sh.H, sh.W
    v, u = np.mgrid[0:H, 0:W]
    idx, w = bilinear(sh, u.ravel(), v.ravel())
    # the pixels of one grid cell share its nodes: gather each cell's 4 x 4 block once, then per pixel
    # from that small table (a per-pixel gather from the full node covariance took 4x longer)
    k = idx.shape[1]
    code = np.zeros(len(idx), np.int64)
    for i in range(k):
        code = code * sh.n + idx[:, i]
    _, first, cell = np.unique(code, return_index=True, return_inverse=True)
    cell_nodes = idx[first]                                        # (n_cells, 4)
    wt = np.ascontiguousarray(w.T)
    out = []
    for view in range(grid.n_views):
        nodes = view * sh.n + cell_nodes
        S = Sig_cc[nodes[:, :, None], nodes[:, None, :]]            # (n_cells, 4, 4)
        q = np.zeros(H * W)
        for i in range(k):                                         # w^T S w over the symmetric half
            for j in range(i, k):
                q += (1.0 if i == j else 2.0) * wt[i] * wt[j] * S[:, i, j][cell]
        out.append(np.maximum(q, 0.0).reshape(H, W))
    return out


COVERAGE_LEVEL = 0.9545
"""Two-sided 2-sigma probability of a Gaussian: the coverage the predictive sigmas are calibrated to."""


@dataclass(frozen=True)
class PropagationScale:
    """Scale factor k of sigma(C_hat) for propagated pixels as a function of their concentration
    ``c = sum w^2 / (sum w)^2`` (``refine.Propagation.concentration``: 1 / the effective number of sources
    the pixel's residual is predicted from). Piecewise linear through ``(centres, k)``, constant below the first
    centre; above the last one k^2 grows by ``slope`` per unit of c, as the variance of a weighted mean does
    (c is the variance share of the weights: Var = a + c b for sources of equal variance b)."""

    centres: np.ndarray
    k: np.ndarray
    slope: float = 0.0

    def __call__(self, concentration) -> np.ndarray:
        c = np.asarray(concentration, np.float64)
        above = np.maximum(c - self.centres[-1], 0.0)
        return np.where(above > 0, np.sqrt(self.k[-1] ** 2 + self.slope * above), np.interp(c, self.centres, self.k))


PROPAGATION_BINS = 8
"""Concentration bins of the leave-one-out calibration of propagated pixels (fewer when there are fewer
than 200 held-out sources per bin)."""


def predictive_scale(V, theta, grid, prop, prior_sigma_var: np.ndarray, data_residual):
    """Scale factors of sigma(C_hat) for pixels without a variable, by leave-one-out cross-validation on the
    consistent variables themselves (no ground truth): (k_prop (``PropagationScale``), k_field). With
    e = log theta - log Z_tilde - c_v(p) a variable's refined residual around the field, e_d the same for its
    data-only solution (the triangulation of its matches: held-out evidence of the pixel's true deviation,
    not shrunk by the prior) and e_loo the edge-aware mean of the *other* sources' e around it (what the
    propagation would give that pixel),

        k_prop(c) = q(|e_d - e_loo| / sigma(C_hat) over held-out sources of concentration ~c, level) / 2,
        k_field   = q(|e_d| / sigma(C_hat), level) / 2,

    so that 2 k sigma(C_hat) covers ``COVERAGE_LEVEL`` of the held-out residuals: propagated pixels (their
    residual predicted from neighbours) and field-only pixels (residual unknown). The quantile, not the MAD,
    sets the scale, so heavy-tailed errors widen the interval instead of being under-covered.

    k_prop depends on the concentration c of the weights that predict the pixel (1 / effective number of
    sources), binned at quantiles of the held-out sources' own leave-one-out concentration and made
    non-decreasing in c: a pixel at the fringe of the matched region is predicted from one or two sources
    and errs more. Above the last bin (a fifth to a quarter of the propagated pixels on the demo families
    have a higher c than any held-out source) k^2 grows linearly in c (``PropagationScale.slope``): on
    weak_conf seed 4 those pixels were covered at 0.845 with k held at the last bin's value, 0.882 now.
    One scale for all propagated pixels (the model before the bins) covered 0.98 of the well-supported ones
    and 0.85 of those with c > 0.2 (weak_conf, seed 0, fused points). (1, 1) with fewer than 50 sources."""
    from mg_factor.refine import neighbour_average
    resid = np.log(np.maximum(theta[:V.n_vars], 1e-12) / V.theta0) - grid.field(theta, V.view_of_var, V.pix_of_var)
    e_d = resid if data_residual is None else np.asarray(data_residual, np.float64)
    src = np.asarray(prop.sources, bool) if prop is not None else np.ones(V.n_vars, bool)
    z_f = np.abs(e_d[src]) / prior_sigma_var[src]
    if len(z_f) < 50:
        return PropagationScale(np.zeros(1), np.ones(1)), 1.0
    k_field = float(np.quantile(z_f, COVERAGE_LEVEL) / 2)
    if prop is None:
        return PropagationScale(np.zeros(1), np.full(1, k_field)), k_field
    d_all, c_all = [], []
    averages = getattr(prop, "averages", None)
    if averages is None:
        averages = neighbour_average(V, resid, src, prop.radius_px, prop.sigma_px, prop.edge_rel)
    for v, (wsum, means, w2) in enumerate(averages):
        s = np.flatnonzero((V.view_of_var == v) & src)
        px = V.pix_of_var[s]
        wo = wsum[px] - 1.0                                     # own weight is exp(0) = 1
        ok = wo >= 0.05
        loo = (wsum[px][ok] * means[px, 0][ok] - resid[s][ok]) / wo[ok]
        d_all.append(np.abs(e_d[s][ok] - loo) / prior_sigma_var[s][ok])
        c_all.append((w2[px][ok] - 1.0) / wo[ok] ** 2)
    d = np.concatenate(d_all) if d_all else np.zeros(0)
    c = np.concatenate(c_all) if c_all else np.zeros(0)
    if len(d) < 50:
        return PropagationScale(np.zeros(1), np.full(1, k_field)), k_field
    n_bins = int(np.clip(len(d) // 200, 1, PROPAGATION_BINS))
    order = np.argsort(c, kind="stable")
    bins = np.array_split(order, n_bins)                    # equal-count bins in concentration
    centres = np.array([np.median(c[b]) for b in bins])
    k = np.maximum.accumulate([np.quantile(d[b], COVERAGE_LEVEL) / 2 for b in bins])
    # Fringe pixels are predicted from fewer sources than any held-out source (c up to 1, the sources' up to
    # ~0.25): extrapolate k^2 linearly in c, with the least-squares slope of the bins' k^2 (never negative).
    slope = float(np.polyfit(centres, k ** 2, 1)[0]) if len(centres) >= 3 and np.ptp(centres) > 0 else 0.0
    return PropagationScale(centres, k, max(slope, 0.0)), k_field


@dataclass(frozen=True)
class _EstimateParts:
    """What the coupled graph's sigma maps take from the estimate alone, not from the marginals: the predictive
    scales of the prior's sigma (``predictive_scale``) and, per view, the largest and smallest variable depth
    within the propagation radius of every pixel (H*W,) with the pixels holding a variable (None without
    propagation). ``depth_sigmas`` computes them while the marginals are still running on another thread."""

    k_prop: object
    k_field: float
    near: Optional[tuple]
    seconds: float


def _estimate_parts(result, V) -> _EstimateParts:
    """The :class:`_EstimateParts` of a coupled ``RefineResult``."""
    t0 = time.perf_counter()
    fe = result.field
    H, W = V.hw
    prop = getattr(result, "propagation", None)
    sig_var = np.empty(V.n_vars)
    for v, ps in enumerate(fe.prior_sigma):
        sel = V.view_of_var == v
        sig_var[sel] = np.asarray(ps, np.float64).reshape(-1)[V.pix_of_var[sel]]
    k_prop, k_field = predictive_scale(V, result.theta, fe.grid, prop, sig_var, fe.data_residual)
    near = None
    if prop is not None:
        R = prop.radius_px
        ker = np.ones((2 * R + 1, 2 * R + 1), np.uint8)
        near = []
        for v in range(len(fe.prior_sigma)):
            sel = V.view_of_var == v
            zmax = np.zeros(H * W, np.float32)
            zmin = np.full(H * W, np.inf, np.float32)
            zmax[V.pix_of_var[sel]] = result.theta[:V.n_vars][sel]
            zmin[V.pix_of_var[sel]] = result.theta[:V.n_vars][sel]
            zmax = cv2.dilate(zmax.reshape(H, W), ker).reshape(-1)
            zmin = cv2.erode(zmin.reshape(H, W), ker, borderValue=np.inf).reshape(-1)
            has = np.zeros(H * W, bool)
            has[V.pix_of_var[sel]] = True
            near.append((zmax, zmin, has))
        near = tuple(near)
    return _EstimateParts(k_prop, k_field, near, time.perf_counter() - t0)


def _coupled_sigma(result, V, sd, reverted, s02, Sig_cc, parts: _EstimateParts) -> list:
    """z-sigma maps of the coupled graph: variables keep their marginal; every other pixel (and a reverted
    variable, which took the field's value) gets the predictive sigma of Z_tilde exp(c_v(p)):
    Z* sqrt(s0^2 Var(c_v(p)) + sigma(C_hat(p))^2), the field's marginal plus the pixel's own deviation from
    the corrected network depth under the fitted prior model."""
    fe = result.field
    var_c = _field_variance_maps(fe.grid, Sig_cc)
    prop = getattr(result, "propagation", None)
    k_prop, k_field = parts.k_prop, parts.k_field
    out = []
    for v, (vc, ps) in enumerate(zip(var_c, fe.prior_sigma)):
        z = np.asarray(result.depth_refined.depth[v], np.float64)
        rel2 = (k_field * np.asarray(ps, np.float64)) ** 2
        if prop is not None:
            k_pix = k_prop(np.asarray(prop.concentration[v], np.float64))
            rel2 = np.where(np.asarray(prop.mask[v], bool), (k_pix * np.asarray(ps, np.float64)) ** 2, rel2)
        rel = np.sqrt(s02 * vc + rel2)
        sig = np.where(z > 0, z * rel, 0.0).reshape(-1)
        if prop is not None:
            # Within the propagation radius of variables, a pixel none of them supports (edge-aware weights
            # ~0) sits at a depth edge or is a flying pixel (measured on seed 0: 18-24 mm median error against
            # ~1 mm for propagated pixels). Its true depth may be either side's, so 2 sigma spans the farthest
            # nearby variable depth: sigma >= max |Z - Z_var| / 2 over the variables within the radius.
            zmax, zmin, has = parts.near[v]
            edge = (zmax > 0) & ~has & ~np.asarray(prop.mask[v], bool).reshape(-1) & (sig > 0)
            zf = z.reshape(-1)[edge]
            spread = np.maximum(np.abs(zmax[edge] - zf), np.abs(zf - zmin[edge]))
            sig[edge] = np.maximum(sig[edge], 0.5 * spread)
        s = np.flatnonzero((V.view_of_var == v) & ~reverted)
        sig[V.pix_of_var[s]] = sd[s]
        out.append(sig.reshape(V.hw))
    return out


def _ray_norms(K: np.ndarray, H: int, W: int) -> np.ndarray:
    uv = pixel_grid(H, W).reshape(-1, 2)
    return np.linalg.norm(pixel_rays(uv, K), axis=1).reshape(H, W)


# --------------------------------------------------------------------------- entry points
@dataclass(frozen=True)
class Posterior:
    """The part of :func:`depth_sigmas` that needs only the graph and the estimate: the marginal variances of
    the information at (theta, poses) and the variance-factor calibration. It does not depend on the dense
    maps the refinement builds after its estimate, so the pipeline computes it on a second thread meanwhile
    (``refine_depths(..., on_estimate=...)``)."""

    theta: np.ndarray
    """The estimate it was computed at (``depth_sigmas`` checks it against the result's)."""
    var_h: np.ndarray
    """[H^-1]_ii of every variable (and field node), before the variance factor."""
    Sig_cc: Optional[np.ndarray]
    """Coupled graph: covariance of the field nodes (None otherwise)."""
    f: np.ndarray
    """Per-variable sandwich factor of the calibration."""
    s02: float
    """Variance factor s0^2."""
    dof: int
    """Redundancy the variance factor was estimated from (rounded)."""
    F: np.ndarray
    """Per-variable local variance factor (chi^2 test)."""
    selected: Optional[tuple]
    """Uncoupled graph: (diag, cov, slot, layout) of the selected inversion (the world covariances with
    free poses read them); None for the coupled graph."""
    seconds: float
    """Wall time of linearise + eliminate + inversion + calibration."""


def marginal_posterior(graph, theta: np.ndarray, poses, config: UncertaintyConfig = UncertaintyConfig()) -> Posterior:
    """Marginals and calibration of ``graph`` at ``theta`` / ``poses`` (see :class:`Posterior`)."""
    t0 = time.perf_counter()
    V = graph.vars
    terms, _, _ = _terms_and_costs(graph, 2, theta, poses, True)
    Sig_cc, selected = None, None
    if graph.coupling is not None:
        # coupled graph: depths eliminated onto the field nodes in closed form, GTSAM the node system
        from mg_factor.factors import node_schur
        pattern = graph.coupled_pattern(2, poses)      # built ahead by the refinement
        pattern = pattern if pattern.matches(terms) else None
        var_h, Sig_cc = node_schur.marginals(node_schur.accumulate(terms, V.n_vars, graph.coupling.n_nodes, pattern),
                                             V.component, min_diag=config.min_information)
    else:
        gfg, layout, slot, _, _ = _information_graph(graph, theta, poses, config.min_information, terms)
        bn = linear.eliminate(gfg, layout, graph.describe_key)
        diag, cov, _ = _selected_inverse(bn, layout)
        var_h = np.einsum("kii->ki", diag).reshape(-1)[slot]
        selected = (diag, cov, slot, layout)
    Sig = _half_noise(graph, theta, poses, config.endpoint_noise)
    f, s02, dof, F = _calibration(graph, terms[0], terms[1] if len(terms) > 1 else None, Sig, config)
    return Posterior(theta, var_h, Sig_cc, f, s02, dof, F, selected, time.perf_counter() - t0)


def depth_sigmas(result, config: UncertaintyConfig = UncertaintyConfig(),
                 posterior: "Posterior | Future | None" = None) -> DepthUncertainty:
    """Marginal sigma of every depth variable of a ``RefineResult`` (see module docstring); ``posterior``:
    its :func:`marginal_posterior`, when already computed (at the result's estimate), or a ``Future`` of it
    (computed on another thread): what needs only the estimate is computed before waiting for it."""
    graph, theta = result.graph, result.theta
    if graph is None or theta is None:
        raise DegenerateError("depth_sigmas: the RefineResult carries no graph (was it built by refine_depths?)")
    V = graph.vars
    coupled = getattr(result, "field", None) is not None
    parts = _estimate_parts(result, V) if coupled else None
    if isinstance(posterior, Future):
        posterior = posterior.result()
    t0 = time.perf_counter() - (parts.seconds if coupled else 0.0)   # the time spent waiting is not counted
    poses = list(result.T_world_cam_refined)
    reverted = getattr(result, "reverted", None)
    if reverted is not None and not V.log_scale:
        reverted = np.asarray(reverted, bool)
    else:
        reverted = np.zeros(V.n_vars, bool)
    if posterior is None:
        posterior = marginal_posterior(graph, theta, poses, config)
    elif not np.array_equal(posterior.theta, theta):
        raise ValueError("depth_sigmas: the posterior was computed at another estimate than the result's")
    var_h, Sig_cc, f, s02, dof, F = (posterior.var_h, posterior.Sig_cc, posterior.f, posterior.s02, posterior.dof,
                                     posterior.F)
    scale = s02 * f * F                                  # per-variable factor on [H^-1]_ii
    var = var_h[:V.n_vars] * scale
    cov_world = None
    if graph.free_poses and not V.log_scale:
        diag, cov, slot, layout = posterior.selected
        D = layout.dim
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
                a = np.sqrt(f[var_i] * F[var_i])       # depth row/column scaled by the sandwich/local factor
                C = np.zeros((7, 7))
                C[0, 0] = diag[k, o, o] * a * a
                C[0, 1:] = C[1:, 0] = (cov[(k, pk)][o] if (k, pk) in cov else 0.0) * a
                C[1:, 1:] = Spp
                cov_world[var_i] = J[n_] @ C @ J[n_].T * s02
    sd = np.sqrt(np.maximum(var, 0))
    rel_err = None
    if coupled:
        sig_z = _coupled_sigma(result, V, sd, reverted, s02, Sig_cc, parts)
        if reverted.any():
            for v in range(len(sig_z)):
                s = np.flatnonzero((V.view_of_var == v) & reverted)
                sd[s] = sig_z[v].reshape(-1)[V.pix_of_var[s]]
            var = np.where(reverted, sd ** 2, var)
    elif not V.log_scale and (reverted.any() or getattr(result, "propagation", None) is not None):
        rel_err = _unrefined_rel_error(V, theta, reverted, config.reverted_window_px)
    if rel_err is not None and reverted.any():
        sd[reverted] = _reverted_sigma(V, rel_err, reverted)
        var = np.where(reverted, sd ** 2, var)
    if coupled:
        pass
    elif V.log_scale:
        scale_sig = V.var_maps(sd, 0.0)
        sig_z = [sm * z for sm, z in zip(scale_sig, V.depth_maps(theta))]
    else:
        sig_z = V.var_maps(sd, 0.0)
        propagation = getattr(result, "propagation", None)
        if propagation is not None:
            _propagated_sigma(V, theta, sd, reverted, propagation, result.depth_refined.depth, sig_z)
            _unpropagated_sigma(V, rel_err, propagation, sig_z)
    H, W = V.hw
    norms: dict = {}
    sig_r = []
    for v, sz in enumerate(sig_z):
        key = tuple(np.asarray(graph.K[v], float).ravel())
        if key not in norms:
            norms[key] = _ray_norms(graph.K[v], H, W)
        sig_r.append(sz * norms[key])
    return DepthUncertainty(tuple(s.astype(np.float32) for s in sig_z), tuple(s.astype(np.float32) for s in sig_r),
                            float(s02), int(dof), var, cov_world, posterior.seconds + time.perf_counter() - t0, F,
                            int(reverted.sum()))
