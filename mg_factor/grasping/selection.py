"""Uncertainty-aware grasp selection: filter (``mg_factor.grasps.filter_grasps``) or rank by contact sigma.

Ranking discounts each grasp's score by the uncertainty of what its fingers will touch::

    score' = score / (1 + (sigma_c / sigma_ref)^2)

with sigma_c the contact sigma of ``filter_grasps`` (the median sigma of each finger's contact patch, worse
side) and ``sigma_ref`` (default 3 mm) the sigma at which the score halves. Grasps whose patches have no
known sigma keep their score. Nothing is removed; the order changes, so the top-k an evaluation (or a robot)
takes prefers well-observed contacts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mg_factor.errors import InputError
from mg_factor.grasps import GraspFilterConfig, filter_grasps


@dataclass(frozen=True)
class SigmaRankConfig:
    """Ranking by contact sigma."""

    sigma_ref_m: float = 0.003
    """Contact sigma at which the score halves, metres (default 0.003)."""
    filter: GraspFilterConfig = field(default_factory=lambda: GraspFilterConfig(min_points=1))
    """Contact-patch settings (band, height); min_points 1 so that every grasp gets a sigma."""


def rank_by_sigma(grasps: np.ndarray, cloud, config: SigmaRankConfig = SigmaRankConfig()) -> np.ndarray:
    """Grasps with discounted scores, sorted by them (best first)."""
    if not config.sigma_ref_m > 0:
        raise InputError("SigmaRankConfig: sigma_ref_m must be > 0")
    g = np.asarray(grasps, np.float64).reshape(-1, 17).copy()
    if len(g) == 0:
        return g
    res = filter_grasps(g, cloud, config.filter)
    cs = res.contact_sigma_m
    known = ~np.all(np.isnan(cs), axis=1)
    sig = np.zeros(len(g))
    sig[known] = np.nanmax(cs[known], axis=1)
    g[:, 0] = g[:, 0] / (1.0 + (sig / config.sigma_ref_m) ** 2)
    return g[np.argsort(-g[:, 0], kind="stable")]


def filter_by_sigma(grasps: np.ndarray, cloud, config: GraspFilterConfig = GraspFilterConfig()) -> np.ndarray:
    """The grasps ``filter_grasps`` keeps (order unchanged)."""
    g = np.asarray(grasps, np.float64).reshape(-1, 17)
    if len(g) == 0:
        return g.copy()
    return filter_grasps(g, cloud, config).kept
