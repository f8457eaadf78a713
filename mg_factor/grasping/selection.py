"""Uncertainty-aware grasp selection: filter (``mg_factor.grasps.filter_grasps``) or rank by sigma-weighted support.

Ranking multiplies each grasp's score by the chance that its closing region really holds surface to close
on, estimated from the cloud points inside it (``mg_factor.grasps`` docstring: the box the fingers sweep)::

    n_eff  = sum_i 1 / (1 + (sigma_i / sigma_ref)^2)        (points of unknown sigma, 0, count 1)
    score' = score * (1 - exp(-n_eff / n_ref))

A point counts half when its sigma equals ``sigma_ref`` (default 3 mm, the generator's smallest finger
clearance ``AntipodalConfig.min_clearance_m``: beyond it the point may lie in the finger's path rather than
between the fingers). ``n_ref`` (default 160) is graspnetAPI's empty-grasp test carried over to the fused
cloud: it needs 10 model points at its 8 mm voxel between the fingers, about 6.4 cm^2 of surface, which is
160 points at the default 2 mm fusion merge voxel. Grasps on well-observed surfaces keep their score
(n_eff >> n_ref); grasps whose fingers would close on a few, uncertain points fall back. Nothing is
removed; the order changes, so the top-k an evaluation (or a robot) takes prefers supported contacts.

By default the score is also multiplied by 1 / (1 + (tan(beta) / 0.5)^2), beta the worse finger's contact
angle measured on a plane through the cloud points it would touch (``SigmaRankConfig.contact_angle_mu``):
``score`` takes the angle from normals over 15 mm, which blur noisy surfaces.

Why support and not the contact patch's sigma: the contact patches lie at the objects' silhouettes,
where the calibrated sigma spans the depth jump while the jaws still close on the surface, so contact
sigma separates failing from succeeding grasps barely better than chance, and discounting by it
(``contact_sigma_ref_m``, off by default) lowered AP on the smooth family (measured, docs/grasps.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from mg_factor.errors import InputError
from mg_factor.grasps import GraspFilterConfig, closing_region_points, contact_patch_angles, filter_grasps


@dataclass(frozen=True)
class SigmaRankConfig:
    """Ranking by sigma-weighted support (module docstring)."""

    sigma_ref_m: float = 0.003
    """Point sigma at which a closing-region point counts half in n_eff, metres (default 0.003, the
    generator's smallest finger clearance)."""
    support_ref_points: float = 160.0
    """n_ref: n_eff at which the score keeps 1 - 1/e = 63 % (default 160: graspnetAPI's 10 model points at
    8 mm, i.e. 6.4 cm^2 of surface, on the 2 mm fusion merge voxel)."""
    contact_angle_mu: Optional[float] = 0.5
    """Further factor 1 / (1 + (tan(beta) / mu)^2), beta the worse finger's contact angle measured on the
    cloud points the jaws would touch (``mg_factor.grasps.contact_patch_angles``: a plane through each
    finger's contact patch), beta capped at 1.5 rad; 0 for a closing region with fewer than 6 points. Default
    0.5, the generator's friction cone. None: off. Why: ``score`` takes the contact angle from Open3D normals
    over 15 mm, which blur a noisy or bent surface; the patch measures it where the fingers close. Measured on
    eight families, seeds 0-4 (docs/grasps.md): mean AP 91.6 plain, 93.6 support alone, 94.2 with it
    (heavy_tail 86.8 / 89.4 / 92.7, precision@10 87.7 / 91.7 / 98.0); never below plain on a family."""
    contact_sigma_ref_m: Optional[float] = None
    """Optional further discount 1 / (1 + (sigma_c / this)^2), sigma_c the worse finger's contact-patch
    sigma (``filter_grasps``), metres; None (default): off. Measured with 3 mm (seeds 0-2, 5 views): AP
    -1.7 on smooth, +2.4 on pixel_noise."""
    filter: GraspFilterConfig = field(default_factory=lambda: GraspFilterConfig(min_points=1))
    """Closing-region geometry (depth base, height) and contact-patch band; min_points 1 so that every
    grasp gets a contact sigma."""


def support_weights(sigma: np.ndarray, sigma_ref_m: float) -> np.ndarray:
    """Each point's weight in n_eff: 1 / (1 + (sigma / sigma_ref)^2); 1 for unknown sigma (0)."""
    s = np.asarray(sigma, float)
    return np.where(s > 0, 1.0 / (1.0 + (s / sigma_ref_m) ** 2), 1.0)


def effective_support(grasps: np.ndarray, cloud, config: SigmaRankConfig = SigmaRankConfig()) -> np.ndarray:
    """n_eff per grasp: the sigma-weighted count of cloud points inside its closing region."""
    w = support_weights(cloud.sigma, config.sigma_ref_m)
    return np.array([w[idx].sum() for idx in closing_region_points(grasps, cloud, config.filter)], float)


def rank_by_sigma(grasps: np.ndarray, cloud, config: SigmaRankConfig = SigmaRankConfig()) -> np.ndarray:
    """Grasps with their scores multiplied by 1 - exp(-n_eff / n_ref) (and the optional contact-sigma
    discount), sorted by them (best first)."""
    c = config
    if not (c.sigma_ref_m > 0 and c.support_ref_points > 0 and np.isfinite(c.sigma_ref_m)
            and np.isfinite(c.support_ref_points)):
        raise InputError(f"SigmaRankConfig: sigma_ref_m ({c.sigma_ref_m!r}) and support_ref_points "
                         f"({c.support_ref_points!r}) must be finite and > 0")
    if c.contact_angle_mu is not None and not 0 < c.contact_angle_mu < np.inf:
        raise InputError(f"SigmaRankConfig: contact_angle_mu ({c.contact_angle_mu!r}) must be None or > 0")
    if c.contact_sigma_ref_m is not None and not 0 < c.contact_sigma_ref_m < np.inf:
        raise InputError(f"SigmaRankConfig: contact_sigma_ref_m ({c.contact_sigma_ref_m!r}) must be None or > 0")
    g = np.asarray(grasps, np.float64).reshape(-1, 17).copy()
    if len(g) == 0:
        return g
    g[:, 0] *= 1.0 - np.exp(-effective_support(g, cloud, c) / c.support_ref_points)
    if c.contact_angle_mu is not None:
        beta = contact_patch_angles(g, cloud, c.filter)
        t = np.tan(np.minimum(np.nan_to_num(beta, nan=1.5), 1.5)) / c.contact_angle_mu
        g[:, 0] *= np.where(np.isnan(beta), 0.0, 1.0 / (1.0 + t ** 2))
    if c.contact_sigma_ref_m is not None:
        cs = filter_grasps(g, cloud, c.filter).contact_sigma_m
        known = ~np.all(np.isnan(cs), axis=1)
        sig = np.zeros(len(g))
        sig[known] = np.nanmax(cs[known], axis=1)
        g[:, 0] /= 1.0 + (sig / c.contact_sigma_ref_m) ** 2
    return g[np.argsort(-g[:, 0], kind="stable")]


def filter_by_sigma(grasps: np.ndarray, cloud, config: GraspFilterConfig = GraspFilterConfig()) -> np.ndarray:
    """The grasps ``filter_grasps`` keeps (order unchanged)."""
    g = np.asarray(grasps, np.float64).reshape(-1, 17)
    if len(g) == 0:
        return g.copy()
    return filter_grasps(g, cloud, config).kept
