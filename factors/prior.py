"""The data (prior) term from the front end: a robust unary factor per depth variable in log depth.

Every per-pixel depth variable ``theta`` (metres) gets the factor

    r = (log theta - log Z_tilde) / sigma(C_hat),     loss  rho_k(|r|)   (Huber, k in sigma units)

toward the scaled network depth ``Z_tilde`` at its pixel. Log depth because the network's error is relative
(scale-like): a per-view scale error and a smooth distortion are additive in log depth. The factor is robust
so that flying pixels and local bias (a few sigma off) do not dominate the matches.

**Noise model of the prior, fitted per scene** (:func:`fit_confidence_sigma`). The network's confidence
``C_hat`` orders pixels by reliability but says nothing about the absolute error, and how strongly it relates
to the error differs between scenes and front ends. The model is

    log sigma(C) = a + b log C,     b <= 0 (more confidence never means more noise),

fitted by robust regression of the log-depth residual of the data-only solution (Stage I without the prior:
every variable is then the triangulation of its matches) on log C: the residuals are binned by confidence
quantile, each bin's sigma is the normalised median absolute deviation (1.4826 MAD, robust to flying pixels
and wrong matches), and (a, b) is the count-weighted least-squares line through the bins' (log C, log sigma).
Only variables with at least two matches enter (their triangulation is over-determined), so the residual
is dominated by the network's error: the triangulation error of such a variable is ~10x smaller on
the scenes measured (``bench/measure_estimator.py`` prints both). Where the confidence carries no
information, b comes out ~0 and the prior is one sigma for the scene.

The same factor exists as a ``gtsam.CustomFactor`` (:func:`make_log_depth_prior_factor`) with GTSAM's
``Robust(Huber(k), Isotropic(sigma))`` noise model; the bulk form is tested equal to it.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from mg_factor.errors import DegenerateError
from mg_factor.factors.robust import huber_loss, huber_weight

MAD_TO_SIGMA = 1.4826
"""Normal consistency constant of the median absolute deviation."""


@dataclass(frozen=True)
class ConfidenceSigmaModel:
    """Fitted ``log sigma(C) = a + b log C`` (sigma: relative depth, i.e. in log depth).

    Attributes:
        a, b: intercept and slope (b <= 0).
        floor: smallest sigma the model returns (relative depth).
        bins: per confidence bin (median C, sigma, count) the line was fitted to.
        n_used: residuals used.
    """

    a: float
    b: float
    floor: float
    bins: tuple = ()
    n_used: int = 0

    def sigma(self, conf: np.ndarray) -> np.ndarray:
        c = np.maximum(np.asarray(conf, np.float64), 1e-6)
        return np.maximum(np.exp(self.a + self.b * np.log(c)), self.floor)

    def as_dict(self) -> dict:
        return {"a": self.a, "b": self.b, "floor": self.floor, "n_used": self.n_used,
                "bins": [list(map(float, b)) for b in self.bins]}


def fit_confidence_sigma(resid_log: np.ndarray, conf: np.ndarray, n_bins: int = 8,
                         floor: float = 2e-4) -> ConfidenceSigmaModel:
    """Robust regression of |log-depth residuals| on log confidence (see module docstring)."""
    r = np.asarray(resid_log, np.float64)
    c = np.maximum(np.asarray(conf, np.float64), 1e-6)
    ok = np.isfinite(r) & np.isfinite(c)
    r, c = r[ok], c[ok]
    if len(r) < 20:
        raise DegenerateError(f"log-depth prior: only {len(r)} usable residuals to fit sigma(confidence) "
                              "(need >= 20 variables with two or more matches)")
    n_bins = int(max(1, min(n_bins, len(r) // 50)))
    edges = np.quantile(c, np.linspace(0, 1, n_bins + 1))
    lab = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, n_bins - 1)
    bins = []
    for b in range(n_bins):
        s = lab == b
        if s.sum() < 10:
            continue
        rb = r[s]
        sig = MAD_TO_SIGMA * np.median(np.abs(rb - np.median(rb)))
        bins.append((float(np.median(c[s])), float(max(sig, floor)), int(s.sum())))
    x = np.log([b[0] for b in bins])
    y = np.log([b[1] for b in bins])
    w = np.array([b[2] for b in bins], float)
    if len(bins) >= 2 and np.ptp(x) > 1e-6:
        xm, ym = np.average(x, weights=w), np.average(y, weights=w)
        slope = float(np.sum(w * (x - xm) * (y - ym)) / np.sum(w * (x - xm) ** 2))
        slope = min(slope, 0.0)
        a = float(ym - slope * xm)
    else:
        slope, a = 0.0, float(np.average(y, weights=w))
    return ConfidenceSigmaModel(a, slope, float(floor), tuple(bins), int(len(r)))


@dataclass(frozen=True)
class LogDepthPrior:
    """Per-variable prior: log Z_tilde (n,), sigma (n,) in log depth, Huber threshold k (sigma units).

    ``scale``: the data terms are weighted by Q alone (``factors.robust``), i.e. their noise is
    ``s0 / sqrt(Q)`` with an unknown unit variance s0^2 (m^2 in Stage I, px^2 in Stage II). The MAP cost in
    the data terms' units is ``sum Q rho(e) + s0^2 sum rho_k(r_prior)``, so the prior's cost and weights are
    multiplied by ``scale = s0^2`` of the stage (estimated from the data-only solution's residuals,
    ``mg_factor.refine``); 1 = whitened units.
    """

    log_z0: np.ndarray
    sigma: np.ndarray
    huber_k: float
    scale: float = 1.0

    def scaled(self, scale: float) -> "LogDepthPrior":
        return LogDepthPrior(self.log_z0, self.sigma, self.huber_k, float(scale))

    def linearize(self, theta: np.ndarray, jac: bool = True):
        """Whitened residuals r (n,), d r / d theta (n,) or None, IRLS weights (n,), costs (n,)."""
        z = np.maximum(theta, 1e-9)
        r = (np.log(z) - self.log_z0) / self.sigma
        a = np.abs(r)
        cost = huber_loss(a, self.huber_k)
        cost = np.where(theta > 0, cost, huber_loss(np.full_like(a, 1e3), self.huber_k))
        w = huber_weight(a, self.huber_k) * self.scale
        J = 1.0 / (z * self.sigma) if jac else None
        return r, J, w, cost * self.scale


def log_depth_prior_error(log_z0: float, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    """CustomFactor error ``log theta - log Z_tilde`` (the noise model holds sigma and the Huber kernel)."""
    theta = values.atVector(this.keys()[0])[0]
    if H is not None:
        H[0] = np.array([[1.0 / theta]])
    return np.array([np.log(theta) - log_z0])


def make_log_depth_prior_factor(key: int, z0: float, sigma: float, huber_k: float) -> gtsam.CustomFactor:
    """``CustomFactor`` equal to the bulk prior of one variable: Robust(Huber(k), Isotropic.Sigma(1, sigma))."""
    model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k),
                                           gtsam.noiseModel.Isotropic.Sigma(1, sigma))
    return gtsam.CustomFactor(model, [key], partial(log_depth_prior_error, float(np.log(z0))))
