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

from dataclasses import replace

from mg_factor.aggregate import aggregate_depths, filter_correspondences
from mg_factor.config import PipelineConfig
from mg_factor.errors import DegenerateError
from mg_factor.evaluation.cloud_metrics import evaluate_fused, sigma_calibration
from mg_factor.evaluation.metrics import consistency_mm, depth_metrics, match_masks, true_scales
from mg_factor.fuse import FusedCloud, fuse, valid_masks
from mg_factor.progress import Progress
from mg_factor.refine import refine_depths
from mg_factor.scale import pose_alignment_scales, recover_scales, typical_depth
from mg_factor.types import Correspondences, DepthMaps, PairPrediction, Scene
from mg_factor.uncertainty import depth_sigmas


@dataclass
class PipelineResult:
    """Outputs of every stage (depth maps are per view, in metres)."""

    scene: Scene
    matches: list                      # tau_Q-filtered correspondences
    depth_hat: DepthMaps               # aggregated, up to scale
    depth_scaled: DepthMaps            # Z_tilde = s_i * Z_hat
    scales: tuple
    depth_stage1: Optional[DepthMaps] = None   # after Stage I (None when refinement is off)
    depth_refined: Optional[DepthMaps] = None  # Z* with sigma (metres along the ray); = depth_scaled when off
    scene_refined: Optional[Scene] = None      # the scene with refined poses (same as scene when poses fixed)
    cloud: Optional[FusedCloud] = None         # fused, filtered cloud with per-point sigma
    cloud_unrefined: Optional[FusedCloud] = None  # the same fusion of depth_scaled (with a reference, when refining)
    fusion_masks: Optional[list] = None        # V_i per view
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
    agg, valid = _aggregate_stage(scene, predictions, matches, config, progress, report)
    sres, scales = _scale_stage(scene, predictions, agg, valid, config, progress, report)
    depth_scaled = agg.depth.scaled(scales)
    masks = match_masks(valid, len(scene), scene.hw)
    m = _metrics(scene, depth_scaled, valid, masks)
    if m is not None:
        report["metrics"]["scaled"] = m
    result = PipelineResult(scene, valid, agg.depth, depth_scaled, tuple(scales), report=report,
                            extras={"masks": masks, "scale": sres, "depth_stages": {}})
    result.depth_refined, result.scene_refined = depth_scaled, scene
    if config.run_refinement:
        _refine_stage(result, config, progress)
    _fuse_stage(result, config, progress)
    return result


def _aggregate_stage(scene, predictions, matches, config: PipelineConfig, progress: Progress, report: dict):
    """Z_hat, C_hat and the tau_Q-filtered correspondences."""
    with progress.stage("aggregation", report["timings_s"]):
        agg = aggregate_depths(predictions, len(scene), config.aggregate)
        valid = filter_correspondences(matches, config.aggregate.tau_q)
        if not valid:
            raise DegenerateError(f"scene '{scene.name}': no correspondence has Q > tau_Q = {config.aggregate.tau_q}")
    n_raw, n_valid = sum(len(m) for m in matches), sum(len(m) for m in valid)
    report["correspondences"] = {"n_raw": n_raw, "n_valid": n_valid, "tau_q": config.aggregate.tau_q}
    progress.log(f"{n_valid}/{n_raw} correspondences pass tau_Q = {config.aggregate.tau_q}")
    return agg, valid


def _scale_stage(scene, predictions, agg, valid, config: PipelineConfig, progress: Progress, report: dict):
    """Triangulation-based s_i (and the pose-alignment baseline, always reported beside it)."""
    timings = report["timings_s"]
    scale_cfg = config.scale
    if config.refine.pose_sigma is not None:
        # Poses declared uncertain: a match only reprojects as well as the poses allow, so widen the gate to
        # 3 sigma of the pose prior's image-space effect (rotation, plus translation over the typical depth).
        rot, trans = config.refine.pose_sigma
        gate = 3 * scene.views[0].K[0, 0] * (rot + trans / typical_depth(scene))
        scale_cfg = replace(scale_cfg, max_reprojection_error_px=max(scale_cfg.max_reprojection_error_px, gate))
    with progress.stage("scale_recovery", timings):
        sres = recover_scales(scene, agg.depth, valid, scale_cfg)
    t = time.perf_counter()
    baseline = pose_alignment_scales(scene, predictions, agg.pair_log_offset)
    timings["pose_alignment_baseline"] = time.perf_counter() - t
    scales = sres.scales if config.scale_source == "triangulation" else baseline
    report["scale"] = {
        "source": config.scale_source,
        "estimator": config.scale.estimator,
        "per_view": list(sres.scales),
        "baseline_per_view": list(baseline),
        "pairs": [list(p) for p in sres.pairs],
        "n_points_per_view": list(sres.n_points),
        "skipped_pairs": [list(s) for s in sres.skipped_pairs],
    }
    truth = true_scales(scene, agg.depth)
    if truth is not None:
        report["scale"]["true_per_view"] = truth
        report["scale"]["per_view_rel_error"] = [abs(s / t_ - 1) for s, t_ in zip(sres.scales, truth)]
        report["scale"]["baseline_rel_error"] = [abs(s / t_ - 1) for s, t_ in zip(baseline, truth)]
    return sres, scales


_REFINEMENT_REPORT_KEYS = ("mode", "iterations", "final_cost", "n_variables", "n_components", "n_factors",
                           "n_correspondences", "before", "after_stage1", "after_stage2", "n_reverted_inconsistent",
                           "n_propagated", "view_groups", "views_without_matches", "dropped")


def _refine_stage(result: PipelineResult, config: PipelineConfig, progress: Progress) -> None:
    """Two-stage refinement, then marginal uncertainty; fills depth_stage1 / depth_refined / scene_refined."""
    scene, valid, report = result.scene, result.matches, result.report
    timings = report["timings_s"]
    with progress.stage("refinement", timings):
        rres = refine_depths(scene, result.depth_scaled, valid, config.refine, progress)
    for k in ("stage1", "stage2", "propagation"):
        if k in rres.stats["timings_s"]:
            timings[k] = rres.stats["timings_s"][k]
    with progress.stage("uncertainty", timings):
        unc = depth_sigmas(rres, config.uncertainty)
    depth_out = DepthMaps(rres.depth_refined.depth, result.depth_scaled.conf, tuple(unc.sigma_ray))
    scene_out = scene
    if config.refine.pose_sigma is not None:
        views = tuple(replace(v, T_world_cam=T) for v, T in zip(scene.views, rres.T_world_cam_refined))
        scene_out = replace(scene, views=views)
    report["refinement"] = {k: rres.stats[k] for k in _REFINEMENT_REPORT_KEYS if k in rres.stats}
    report["uncertainty"] = {"variances_s": unc.seconds, "variance_factor": unc.variance_factor, "dof": unc.dof,
                             "n_reverted": unc.n_reverted}
    if unc.local_factor is not None and len(unc.local_factor):
        report["uncertainty"]["share_inflated"] = float(np.mean(unc.local_factor > 1))
    if unc.cov_world is not None:  # free poses: full 3x3 world covariance of every variable's point
        V = rres.graph.vars
        W = scene.hw[1]
        result.extras["cov_world"] = [
            {"cov_pixel": np.stack([V.pix_of_var[s] % W, V.pix_of_var[s] // W], 1).astype(np.int32),
             "cov_world": unc.cov_world[s].astype(np.float32)}
            for s in (np.flatnonzero(V.view_of_var == k) for k in range(len(scene)))]
    result.depth_stage1, result.depth_refined, result.scene_refined = rres.depth_stage1, depth_out, scene_out
    result.extras.update(refine=rres, uncertainty=unc, depth_stages={"stage1": rres.depth_stage1, "refined": depth_out})
    poses = [v.T_world_cam for v in scene_out.views]
    for name, dm in (("stage1", rres.depth_stage1), ("refined", depth_out)):
        m = _metrics(scene_out, dm, valid, result.extras["masks"])
        if m is not None:
            m["consistency_mm"] = consistency_mm(scene, dm, valid, poses)
            report["metrics"][name] = m


def _fuse_stage(result: PipelineResult, config: PipelineConfig, progress: Progress) -> None:
    """Fusion of the final depth; with reference depth also the unrefined fusion and sigma calibration."""
    scene, scene_out, depth_out, valid, report = (result.scene, result.scene_refined, result.depth_refined,
                                                  result.matches, result.report)
    with progress.stage("fusion", report["timings_s"]):
        result.fusion_masks = valid_masks(scene_out, depth_out, valid, config.fuse)
        result.cloud = fuse(scene_out, depth_out, valid, config.fuse)
    progress.log(f"fused cloud: {len(result.cloud.points)} points")
    # Reference clouds always come from the input scene: with free poses the refined poses are estimates.
    fm = evaluate_fused(result.cloud, scene, config.fuse)
    if fm is None:
        return
    report["metrics"]["fused"] = fm
    if config.fuse_unrefined and config.run_refinement:
        result.cloud_unrefined = fuse(scene, result.depth_scaled, valid, config.fuse)
        report["metrics"]["fused_unrefined"] = evaluate_fused(result.cloud_unrefined, scene, config.fuse)
    cal = sigma_calibration(result.cloud, scene) if config.run_refinement else None
    if cal is not None:
        report.setdefault("uncertainty", {}).update(cal)
