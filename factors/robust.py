"""Robust kernels, written to match GTSAM's ``noiseModel.mEstimator`` (Huber, Cauchy, GemanMcClure) exactly.

GTSAM's robust noise model ``Robust(Huber(k), Isotropic.Sigma(m, sigma))`` applies the kernel to the norm of
the *whitened* error ``x = ||e|| / sigma``: loss ``rho_k(x) = x^2/2`` for ``x <= k``, ``k x - k^2/2`` above, and
IRLS weight ``w(x) = min(1, k / x)``. Our factors weight each correspondence by ``Q * rho_delta(||e||)`` (paper
eqs. 9 and 12). That is the GTSAM model with ``sigma = 1 / sqrt(Q)`` and ``k = delta * sqrt(Q)``, because then
``rho_k(sqrt(Q) ||e||) = Q rho_delta(||e||)``; :func:`gtsam_huber_model` builds it, and the bulk path uses
:func:`huber_weight` / :func:`huber_loss` below (tested against GTSAM's own ``weight`` / ``loss``).
"""
from __future__ import annotations

import gtsam
import numpy as np


def huber_loss(err_norm: np.ndarray, delta: float) -> np.ndarray:
    """Huber penalty rho_delta of (non-negative) error norms, GTSAM's convention (x^2/2 inside)."""
    x = np.abs(err_norm)
    return np.where(x <= delta, 0.5 * x * x, delta * x - 0.5 * delta * delta)


def huber_weight(err_norm: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weight psi(x)/x = min(1, delta / x) (1 at x = 0)."""
    x = np.abs(err_norm)
    return np.where(x <= delta, 1.0, delta / np.maximum(x, 1e-300))


def gtsam_huber_model(dim: int, q: float, delta: float) -> gtsam.noiseModel.Robust:
    """GTSAM noise model whose loss equals ``q * huber_loss(||e||, delta)`` for a ``dim``-vector error e."""
    sq = float(np.sqrt(q))
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(delta * sq),
                                          gtsam.noiseModel.Isotropic.Sigma(dim, 1.0 / sq))


def cauchy_loss(err_norm: np.ndarray, k: float) -> np.ndarray:
    """Cauchy penalty (GTSAM ``mEstimator.Cauchy(k)``): k^2/2 log(1 + x^2/k^2)."""
    x = np.abs(err_norm)
    return 0.5 * k * k * np.log1p((x / k) ** 2)


def cauchy_weight(err_norm: np.ndarray, k: float) -> np.ndarray:
    """IRLS weight of the Cauchy kernel: k^2 / (k^2 + x^2)."""
    x = np.abs(err_norm)
    return k * k / (k * k + x * x)


def geman_mcclure_loss(err_norm: np.ndarray, c: float) -> np.ndarray:
    """Geman-McClure penalty (GTSAM ``mEstimator.GemanMcClure(c)``): c^2 x^2 / (2 (c^2 + x^2))."""
    x2 = np.abs(err_norm) ** 2
    return 0.5 * c * c * x2 / (c * c + x2)


def geman_mcclure_weight(err_norm: np.ndarray, c: float) -> np.ndarray:
    """IRLS weight of the Geman-McClure kernel: c^4 / (c^2 + x^2)^2."""
    x2 = np.abs(err_norm) ** 2
    return c ** 4 / (c * c + x2) ** 2


KERNELS = {"huber": (huber_loss, huber_weight), "cauchy": (cauchy_loss, cauchy_weight),
           "geman_mcclure": (geman_mcclure_loss, geman_mcclure_weight)}
"""name -> (loss, weight) of the robust kernels the 3D-consistency factors can use (``RefineConfig.kernel_3d``).
Each is quadratic (weight 1) at zero error and scaled by its threshold, so one threshold value means "the
error at which a match stops counting fully" for all three; Cauchy and Geman-McClure are redescending
(a gross match's influence goes to zero), Huber's stays constant."""
