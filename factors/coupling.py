"""Coupling within a view: a per-view log-depth correction field on a coarse control grid.

The front end's depth error is mostly smooth within a view (a per-view scale residue, low-frequency
distortion, depth-dependent warp), plus per-pixel noise. The graph carries that structure explicitly: every
view ``v`` gets a grid of control nodes ``c_v[n]`` (log-depth corrections, unitless) every ``spacing_px``
pixels, and the correction at pixel p is the bilinear interpolation ``c_v(p) = sum_k w_k(p) c_v[n_k(p)]``.

Terms (each with its stated noise model; all whitened, multiplied by the stage's unit variance s0^2 like the
log-depth prior, ``factors.prior.LogDepthPrior``):

* the **data (prior) term** of every per-pixel depth variable now points at the corrected network depth,

      r_p = (log theta_p - log Z_tilde(p) - c_v(p)) / sigma(C_hat(p)),   Huber(k) in sigma units,

  so the per-pixel variable is the *residual* of the pixel around the smooth field, and the matches of all
  pixels of a view inform the field together (:func:`coupled_prior_error` is its CustomFactor error);
* **membrane smoothness** between 4-neighbouring nodes: ``c_v[a] - c_v[b] ~ N(0, smooth_sigma^2)`` per node
  step, Gaussian (a first-order random walk: the field's change over one grid step);
* a weak **zero-mean node prior** ``c_v[n] ~ N(0, node_sigma^2)``, which only matters where a view has no
  match at all (it makes an unobserved field well posed instead of a padded diagonal).

Dense depth for every pixel is then the estimate itself: ``Z*(p) = Z_tilde(p) exp(c_v(p))`` where no depth
variable sits, the variable's value where one does; its sigma is the marginal of ``c_v(p)`` plus the pixel's
own deviation from the field (``mg_factor.uncertainty``).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from mg_factor.factors.consistency import Linearized
from mg_factor.factors.linear import ResidualTerm
from mg_factor.factors.robust import huber_loss, huber_weight


@dataclass(frozen=True)
class GridShape:
    """Node layout of one view: ``ny x nx`` nodes at pixel positions ``(ix * spacing, iy * spacing)``."""

    H: int
    W: int
    spacing_px: float

    @property
    def nx(self) -> int:
        return int(np.ceil((self.W - 1) / self.spacing_px)) + 1

    @property
    def ny(self) -> int:
        return int(np.ceil((self.H - 1) / self.spacing_px)) + 1

    @property
    def n(self) -> int:
        return self.nx * self.ny


def bilinear(shape: GridShape, u: np.ndarray, v: np.ndarray):
    """Node indices (n, 4) within one view and weights (n, 4) of pixels (u, v) (float, in the image)."""
    gx = np.clip(np.asarray(u, np.float64) / shape.spacing_px, 0, shape.nx - 1)
    gy = np.clip(np.asarray(v, np.float64) / shape.spacing_px, 0, shape.ny - 1)
    x0 = np.minimum(np.floor(gx).astype(np.int64), shape.nx - 2)
    y0 = np.minimum(np.floor(gy).astype(np.int64), shape.ny - 2)
    fx, fy = gx - x0, gy - y0
    idx = np.stack([y0 * shape.nx + x0, y0 * shape.nx + x0 + 1, (y0 + 1) * shape.nx + x0,
                    (y0 + 1) * shape.nx + x0 + 1], 1)
    w = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    return idx, w


class CorrectionGrid:
    """The control nodes of every view, appended after the per-pixel depth variables in the state vector.

    Args:
        n_views, hw: number of views and image size.
        spacing_px: node spacing, pixels.
        offset: index of the first node in the full state vector (= number of per-pixel variables).
        smooth_sigma: sigma of the difference of 4-neighbouring nodes (log depth per node step).
        node_sigma: sigma of the zero-mean prior on each node (log depth).
    """

    def __init__(self, n_views: int, hw: tuple, spacing_px: float, offset: int, smooth_sigma: float,
                 node_sigma: float):
        self.shape = GridShape(int(hw[0]), int(hw[1]), float(spacing_px))
        self.n_views, self.offset = int(n_views), int(offset)
        self.smooth_sigma, self.node_sigma = float(smooth_sigma), float(node_sigma)
        self.n_nodes = self.n_views * self.shape.n
        nx, ny = self.shape.nx, self.shape.ny
        a_h = (np.arange(ny)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
        a_v = (np.arange(ny - 1)[:, None] * nx + np.arange(nx)[None, :]).ravel()
        a = np.r_[a_h, a_v]
        b = np.r_[a_h + 1, a_v + nx]
        base = (np.arange(self.n_views) * self.shape.n)[:, None]
        self.edge_a = (base + a[None, :]).ravel() + self.offset
        self.edge_b = (base + b[None, :]).ravel() + self.offset

    def node_index(self, view: np.ndarray, local: np.ndarray) -> np.ndarray:
        """Full-state index of node ``local`` (per-view index) of ``view``."""
        return self.offset + np.asarray(view, np.int64)[..., None] * self.shape.n + local

    def weights(self, view: np.ndarray, pix: np.ndarray):
        """Full-state node indices (n, 4) and bilinear weights (n, 4) of flat pixels ``pix`` of ``view``."""
        W = self.shape.W
        pix = np.asarray(pix, np.int64)
        idx, w = bilinear(self.shape, pix % W, pix // W)
        return self.node_index(view, idx), w

    def field(self, theta: np.ndarray, view: np.ndarray, pix: np.ndarray) -> np.ndarray:
        """c_v(p) at flat pixels ``pix`` of ``view`` from the full state ``theta``."""
        idx, w = self.weights(view, pix)
        return np.sum(theta[idx] * w, axis=1)

    def field_maps(self, theta: np.ndarray) -> list[np.ndarray]:
        """Per view H x W correction maps c_v (log depth)."""
        H, W = self.shape.H, self.shape.W
        if getattr(self, "_image_weights", None) is None:      # the same for every view and every call
            v, u = np.mgrid[0:H, 0:W]
            self._image_weights = bilinear(self.shape, u.ravel(), v.ravel())
        idx, w = self._image_weights
        out = []
        for k in range(self.n_views):
            nodes = theta[self.offset + k * self.shape.n: self.offset + (k + 1) * self.shape.n]
            out.append(np.sum(nodes[idx] * w, axis=1).reshape(H, W))
        return out

    def terms(self, theta: np.ndarray, scale: float, jac: bool = True):
        """Smoothness and node-prior terms: ([ResidualTerm, ResidualTerm], cost per edge and node,
        owner variable of each cost entry). Costs and weights carry ``scale`` (the stage's s0^2)."""
        ca, cb = theta[self.edge_a], theta[self.edge_b]
        r_s = (ca - cb) / self.smooth_sigma
        m = len(r_s)
        J_s = np.empty((m, 1, 2))
        J_s[:, 0, 0], J_s[:, 0, 1] = 1.0 / self.smooth_sigma, -1.0 / self.smooth_sigma
        smooth = ResidualTerm(Linearized(r_s[:, None], J_s if jac else None), np.full(m, scale),
                              np.stack([self.edge_a, self.edge_b], 1))
        nodes = np.arange(self.offset, self.offset + self.n_nodes)
        r_n = theta[nodes] / self.node_sigma
        node = ResidualTerm(Linearized(r_n[:, None], np.full((self.n_nodes, 1, 1), 1.0 / self.node_sigma)
                                       if jac else None), np.full(self.n_nodes, scale), nodes[:, None])
        cost = scale * 0.5 * np.r_[r_s ** 2, r_n ** 2]
        return [smooth, node], cost, np.r_[self.edge_a, nodes]

    def describe(self, index: int) -> str:
        local = int(index) - self.offset
        v, n = divmod(local, self.shape.n)
        iy, ix = divmod(n, self.shape.nx)
        return (f"correction-field node (ix={ix}, iy={iy}) of view {v} (pixel "
                f"u={ix * self.shape.spacing_px:g}, v={iy * self.shape.spacing_px:g})")


@dataclass(frozen=True)
class CoupledLogDepthPrior:
    """The log-depth prior of every per-pixel variable toward Z_tilde exp(c_v(p)) (see module docstring).

    Attributes:
        log_z0: (n,) log Z_tilde at each variable's pixel; sigma: (n,) in log depth; huber_k: threshold
        (sigma units); node_idx, node_w: (n, 4) full-state node indices and bilinear weights; scale: s0^2.
    """

    log_z0: np.ndarray
    sigma: np.ndarray
    huber_k: float
    node_idx: np.ndarray
    node_w: np.ndarray
    scale: float = 1.0

    def scaled(self, scale: float) -> "CoupledLogDepthPrior":
        return CoupledLogDepthPrior(self.log_z0, self.sigma, self.huber_k, self.node_idx, self.node_w, float(scale))

    def with_sigma(self, sigma: np.ndarray) -> "CoupledLogDepthPrior":
        return CoupledLogDepthPrior(self.log_z0, np.asarray(sigma, np.float64), self.huber_k, self.node_idx,
                                    self.node_w, self.scale)

    def residual(self, theta: np.ndarray) -> np.ndarray:
        """Unwhitened log residual log theta - log Z_tilde - c(p) of every variable (n,)."""
        n = len(self.log_z0)
        z = np.maximum(theta[:n], 1e-9)
        return np.log(z) - self.log_z0 - np.sum(theta[self.node_idx] * self.node_w, axis=1)

    def term(self, theta: np.ndarray, jac: bool = True):
        """(ResidualTerm with columns [variable, 4 nodes], cost per variable)."""
        n = len(self.log_z0)
        z = np.maximum(theta[:n], 1e-9)
        r = self.residual(theta) / self.sigma
        a = np.abs(r)
        cost = huber_loss(a, self.huber_k)
        cost = np.where(theta[:n] > 0, cost, huber_loss(np.full_like(a, 1e3), self.huber_k)) * self.scale
        w = huber_weight(a, self.huber_k) * self.scale
        J = None
        if jac:
            J = np.empty((n, 1, 5))
            J[:, 0, 0] = 1.0 / (z * self.sigma)
            J[:, 0, 1:] = -self.node_w / self.sigma[:, None]
        var = np.concatenate([np.arange(n)[:, None], self.node_idx], 1)
        return ResidualTerm(Linearized(r[:, None], J), w, var), cost


def coupled_prior_error(log_z0: float, node_w: np.ndarray, this: gtsam.CustomFactor, values: gtsam.Values,
                        H) -> np.ndarray:
    """CustomFactor error ``log theta - log Z_tilde - sum_k w_k c_k`` over keys [theta, c_1..c_4]."""
    keys = this.keys()
    theta = values.atVector(keys[0])[0]
    c = np.array([values.atVector(k)[0] for k in keys[1:]])
    if H is not None:
        H[0] = np.array([[1.0 / theta]])
        for k in range(4):
            H[k + 1] = np.array([[-node_w[k]]])
    return np.array([np.log(theta) - log_z0 - float(node_w @ c)])


def make_coupled_prior_factor(keys: list, z0: float, node_w: np.ndarray, sigma: float,
                              huber_k: float) -> gtsam.CustomFactor:
    """``CustomFactor`` equal to one row of :class:`CoupledLogDepthPrior` (keys: depth, then the 4 nodes)."""
    model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
                                           gtsam.noiseModel.Isotropic.Sigma(1, sigma))
    return gtsam.CustomFactor(model, [int(k) for k in keys],
                              partial(coupled_prior_error, float(np.log(z0)), np.asarray(node_w, float)))
