"""The pipeline after the front end: aggregation -> scale recovery -> refinement -> uncertainty -> fusion.

``run_pipeline`` is shared by ``mg-factor demo`` (synthetic) and ``mg-factor reconstruct`` (real captures).
It returns the intermediate depth maps and a JSON-ready report; writing files is the caller's job
(``mg_factor.io``), so a failure in any stage leaves nothing half-written.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from mg_factor.aggregate import aggregate_depths, filter_correspondences
from mg_factor.config import PipelineConfig
from mg_factor.errors import DegenerateError
from mg_factor.evaluation.metrics import depth_metrics, match_masks, true_scales
from mg_factor.progress import Progress
from mg_factor.scale import pose_alignment_scales, recover_scales
from mg_factor.types import Correspondences, DepthMaps, PairPrediction, Scene


@dataclass
class PipelineResult:
    """Outputs of every stage (depth maps are per view, in metres)."""

    scene: Scene
    matches: list                      # tau_Q-filtered correspondences
    depth_hat: DepthMaps               # aggregated, up to scale
    depth_scaled: DepthMaps            # Z_tilde = s_i * Z_hat
    scales: tuple
    report: dict = field(default_factory=dict)
    extras: dict = field(default_factory=dict)


def _metrics(scene: Scene, depth: DepthMaps, matches, masks) -> Optional[dict]:
    if all(v.depth is None for v in scene.views):
        return None
    return depth_metrics(scene, depth, matches, masks)


def run_pipeline(scene: Scene, predictions: Sequence[PairPrediction], matches: Sequence[Correspondences],
                 config: PipelineConfig = PipelineConfig(), progress: Optional[Progress] = None) -> PipelineResult:
    """Run every stage after the front end on one scene."""
    progress = progress or Progress(quiet=True)
    timings: dict = {}
    report: dict = {"scene": scene.name, "source": scene.source, "n_views": len(scene),
                    "views": [v.name for v in scene.views], "timings_s": timings, "metrics": {}}

    with progress.stage("aggregation", timings):
        agg = aggregate_depths(predictions, len(scene), config.aggregate)
        valid = filter_correspondences(matches, config.aggregate.tau_q)
        if not valid:
            raise DegenerateError(f"scene '{scene.name}': no correspondence has Q > tau_Q = {config.aggregate.tau_q}")
    n_raw, n_valid = sum(len(m) for m in matches), sum(len(m) for m in valid)
    report["correspondences"] = {"n_raw": n_raw, "n_valid": n_valid, "tau_q": config.aggregate.tau_q}
    progress.log(f"{n_valid}/{n_raw} correspondences pass tau_Q = {config.aggregate.tau_q}")

    with progress.stage("scale_recovery", timings):
        sres = recover_scales(scene, agg.depth, valid, config.scale)
    t = time.perf_counter()
    baseline = pose_alignment_scales(scene, predictions, agg.pair_log_offset)
    timings["pose_alignment_baseline"] = time.perf_counter() - t
    scales = sres.scales if config.scale_source == "triangulation" else baseline
    depth_scaled = agg.depth.scaled(scales)
    truth = true_scales(scene, agg.depth)
    report["scale"] = {
        "source": config.scale_source,
        "estimator": config.scale.estimator,
        "per_view": list(sres.scales),
        "baseline_per_view": list(baseline),
        "pairs": [list(p) for p in sres.pairs],
        "n_points_per_view": list(sres.n_points),
        "skipped_pairs": [list(s) for s in sres.skipped_pairs],
    }
    if truth is not None:
        report["scale"]["true_per_view"] = truth
        report["scale"]["per_view_rel_error"] = [abs(s / t_ - 1) for s, t_ in zip(sres.scales, truth)]
        report["scale"]["baseline_rel_error"] = [abs(s / t_ - 1) for s, t_ in zip(baseline, truth)]

    masks = match_masks(valid, len(scene), scene.hw)
    m = _metrics(scene, depth_scaled, valid, masks)
    if m is not None:
        report["metrics"]["scaled"] = m
    return PipelineResult(scene, valid, agg.depth, depth_scaled, tuple(scales), report, {"masks": masks, "scale": sres})
