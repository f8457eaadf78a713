"""Stage 1 (paper §III-B): confidence-weighted depth aggregation and correspondence filtering.

For view i, every ordered pair (i, j) predicts the pointmap ``X_ii`` of image i in camera i's frame,
each at its own unknown scale ``s_ij``. Averaging such depths directly would mix scales, so each
pair's depth is first brought to a common per-view scale: the log-ratio of every pair's depth to the
pair-wise median log depth of the view is estimated robustly (median over pixels both predict with
confidence), and each pair is divided by exp(its offset from the mean of these offsets). The common
scale is therefore the geometric mean of the pairs' scales; it stays unknown in metres until scale
recovery (``mg_factor.scale``). ``Z_hat_i`` is then the ``C_ii``-weighted mean of the normalised
depths and ``C_hat_i`` the plain mean of ``C_ii`` over the pairs (paper: "average reliability").
"""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from mg_factor.errors import DegenerateError, InputError
from mg_factor.types import Correspondences, DepthMaps, PairPrediction


@dataclass(frozen=True)
class AggregateConfig:
    """Depth aggregation and correspondence filtering."""

    tau_q: float = 3.0
    """Keep correspondences with match confidence Q_{i->j} > tau_q (paper: 3.0 on GraspNet, 1.0 on real robots)."""
    min_conf_for_scale_alignment: float = 1.5
    """Pixels with C_ii at or below this are ignored when estimating the per-pair scale offsets (unitless)."""


@dataclass(frozen=True)
class Aggregation:
    """Output of aggregation.

    Attributes:
        depth: ``Z_hat`` (depth) and ``C_hat`` (conf) per view, in each view's common (unknown) scale.
        pair_log_offset: {(i, j): log of the factor that pair (i, j)'s depth of view i was divided by}.
        weights: {(i, j): the per-pixel weights C_ii used for pair (i, j) (normalised to sum 1 per pixel)}
            -- kept for tests and diagnostics.
    """

    depth: DepthMaps
    pair_log_offset: dict
    weights: dict


def aggregate_depths(predictions: Sequence[PairPrediction], n_views: int,
                     config: AggregateConfig = AggregateConfig()) -> Aggregation:
    """Confidence-weighted aggregation of each view's depth over all pairs that predict it."""
    by_view: dict[int, list[PairPrediction]] = defaultdict(list)
    for p in predictions:
        if not (0 <= p.i < n_views and 0 <= p.j < n_views):
            raise InputError(f"prediction ({p.i}, {p.j}): view index out of range for {n_views} views")
        by_view[p.i].append(p)
    missing = [i for i in range(n_views) if not by_view[i]]
    if missing:
        raise DegenerateError(f"no two-view prediction has views {missing} as first image; "
                              "each view needs at least one pair (i, j)")
    depths, confs, offsets, weights = [], [], {}, {}
    for i in range(n_views):
        preds = by_view[i]
        Z = np.stack([p.X_ii[..., 2] for p in preds]).astype(np.float64)  # P x H x W
        C = np.stack([p.C_ii for p in preds]).astype(np.float64)
        logz = np.log(Z)
        ref = np.median(logz, axis=0)
        good = np.all(C > config.min_conf_for_scale_alignment, axis=0)
        if good.sum() < 100:  # fall back to all pixels for tiny / low-confidence images
            good = np.ones_like(good)
        off = np.array([np.median(lz[good] - ref[good]) for lz in logz])
        off -= off.mean()
        Zn = Z * np.exp(-off)[:, None, None]
        wsum = C.sum(axis=0)
        w = C / np.where(wsum > 0, wsum, 1.0)
        zhat = np.where(wsum > 0, (w * Zn).sum(axis=0), np.exp(np.log(Zn).mean(axis=0)))
        depths.append(zhat.astype(np.float32))
        confs.append(C.mean(axis=0).astype(np.float32))
        for p, o, wk in zip(preds, off, w):
            offsets[(p.i, p.j)] = float(o)
            weights[(p.i, p.j)] = wk.astype(np.float32)
    return Aggregation(DepthMaps(tuple(depths), tuple(confs)), offsets, weights)


def filter_correspondences(matches: Sequence[Correspondences], tau_q: float) -> list[Correspondences]:
    """Keep correspondences with Q > tau_q (paper eq. 4); pairs left empty are dropped."""
    out = []
    for m in matches:
        keep = m.conf > tau_q
        if np.any(keep):
            out.append(m.subset(keep))
    return out
