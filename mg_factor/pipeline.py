"""The pipeline after the front end: aggregation -> scale recovery -> refinement -> uncertainty -> fusion.

``run_pipeline`` is shared by ``mg-factor demo`` (synthetic) and ``mg-factor reconstruct`` (real captures).
It returns the intermediate depth maps and a JSON-ready report; writing files is the caller's job
(``mg_factor.io``), so a failure in any stage leaves nothing half-written.
"""
from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Optional, Sequence

import numpy as np

from mg_factor.aggregate import aggregate_depths, filter_correspondences
from mg_factor.config import PipelineConfig
from mg_factor.errors import DegenerateError
from mg_factor.evaluation.cloud_metrics import evaluate_fused, sigma_calibration
from mg_factor.evaluation.metrics import (PIXEL_SET_DOC, PixelSets, consistency_mm, match_masks, pixel_set_metrics,
                                          pixel_sets, true_scales)
from mg_factor.fuse import FusedCloud, fuse, segmentation_masks, valid_masks
from mg_factor.progress import Progress
from mg_factor.refine import RefineResult, refine_depths
from mg_factor.scale import ScaleResult, pose_alignment_scales, recover_scales, typical_depth
from mg_factor.types import Correspondences, DepthMaps, PairPrediction, Scene
from mg_factor.uncertainty import DepthUncertainty, depth_sigmas, marginal_posterior


@dataclass
class PipelineResult:
    """Outputs of every stage (depth maps are per view, in metres; masks are per view H x W bool)."""

    scene: Scene
    matches: list                      # tau_Q-filtered correspondences
    depth_hat: DepthMaps               # aggregated, up to scale
    depth_scaled: DepthMaps            # Z_tilde = s_i * Z_hat
    scales: tuple
    scale_result: Optional[ScaleResult] = None      # triangulation-based scale recovery (diagnostics)
    matched_masks: Optional[list] = None       # pixels holding a depth variable (rounded match pixels)
    depth_stage1: Optional[DepthMaps] = None   # after Stage I (None when refinement is off)
    depth_refined: Optional[DepthMaps] = None  # Z* with sigma (metres along the ray); = depth_scaled when off
    scene_refined: Optional[Scene] = None      # the scene with refined poses (same as scene when poses fixed)
    refine_result: Optional[RefineResult] = None    # graph, theta, stats (None when refinement is off)
    uncertainty: Optional[DepthUncertainty] = None  # marginal sigmas (None when refinement is off)
    propagated_masks: Optional[list] = None    # pixels whose Z* is a propagated correction (no variable)
    cov_world: Optional[list] = None           # free poses: per view {"cov_pixel", "cov_world"} of the variables
    segmentation: Optional[list] = None        # S_i used by the fusion
    cloud: Optional[FusedCloud] = None         # fused, filtered cloud with per-point sigma
    fusion_masks: Optional[list] = None        # V_i per view (of the final depth)
    pixel_sets: Optional[PixelSets] = None     # the named sets of the final cloud (report.json metrics)
    cloud_unrefined: Optional[FusedCloud] = None  # the same fusion of depth_scaled (with a reference, when refining)
    fusion_masks_unrefined: Optional[list] = None  # V_i of depth_scaled (when cloud_unrefined was fused)
    pixel_sets_unrefined: Optional[PixelSets] = None  # the named sets of cloud_unrefined
    report: dict = field(default_factory=dict)

    def depth_stages(self) -> dict:
        """{'scaled', 'stage1', 'refined'}: the depth after each stage that ran."""
        out = {"scaled": self.depth_scaled}
        if self.depth_stage1 is not None:
            out.update(stage1=self.depth_stage1, refined=self.depth_refined)
        return out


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
    result = PipelineResult(scene, valid, agg.depth, depth_scaled, tuple(scales), scale_result=sres,
                            matched_masks=match_masks(valid, len(scene), scene.hw), report=report)
    result.depth_refined, result.scene_refined = depth_scaled, scene
    if config.run_refinement:
        _refine_stage(result, config, progress)
    _fuse_stage(result, config, progress)
    _depth_metrics_stage(result)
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
                           "n_propagated", "view_groups", "views_without_matches", "dropped", "prior_model",
                           "kernel_3d", "outlier_share_3d")


def _refine_stage(result: PipelineResult, config: PipelineConfig, progress: Progress) -> None:
    """Two-stage refinement, then marginal uncertainty; fills depth_stage1 / depth_refined / scene_refined."""
    scene, valid, report = result.scene, result.matches, result.report
    timings = report["timings_s"]
    # The marginals need only the graph and the estimate: they run on a second thread while the refinement
    # builds its dense maps and propagation (measured at 5 views: 0.61 -> 0.40-0.45 s for the two together;
    # the compiled loops release the GIL), and while depth_sigmas computes what needs only the estimate.
    # "uncertainty" is then the wall time after the refinement.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mg-factor-marginals") as pool:
        posterior = []

        def start_marginals(graph, theta, poses):
            posterior.append(pool.submit(marginal_posterior, graph, theta, poses, config.uncertainty))

        with progress.stage("refinement", timings):
            rres = refine_depths(scene, result.depth_scaled, valid, config.refine, progress, start_marginals)
        for k in ("stage1", "stage2", "propagation"):
            if k in rres.stats["timings_s"]:
                timings[k] = rres.stats["timings_s"][k]
        with progress.stage("uncertainty", timings):
            unc = depth_sigmas(rres, config.uncertainty, posterior[0] if posterior else None)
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
        result.cov_world = [
            {"cov_pixel": np.stack([V.pix_of_var[s] % W, V.pix_of_var[s] // W], 1).astype(np.int32),
             "cov_world": unc.cov_world[s].astype(np.float32)}
            for s in (np.flatnonzero(V.view_of_var == k) for k in range(len(scene)))]
    result.depth_stage1, result.depth_refined, result.scene_refined = rres.depth_stage1, depth_out, scene_out
    result.refine_result, result.uncertainty = rres, unc
    result.matched_masks = _variable_masks(rres, scene) or result.matched_masks
    if rres.propagation is not None:
        result.propagated_masks = [np.asarray(m, bool) for m in rres.propagation.mask]


def _variable_masks(rres: RefineResult, scene: Scene) -> Optional[list]:
    """Per view, the pixels of the per-pixel depth variables (None for other variable kinds)."""
    V = getattr(rres.graph, "vars", None)
    if V is None or getattr(V, "mode", None) != "pixel":
        return None
    H, W = scene.hw
    masks = [np.zeros(H * W, bool) for _ in range(len(scene))]
    for k in range(len(scene)):
        masks[k][V.pix_of_var[V.view_of_var == k]] = True
    return [m.reshape(H, W) for m in masks]


def _fuse_stage(result: PipelineResult, config: PipelineConfig, progress: Progress) -> None:
    """Fusion of the final depth; with reference depth also the unrefined fusion and sigma calibration."""
    scene, scene_out, depth_out, valid, report = (result.scene, result.scene_refined, result.depth_refined,
                                                  result.matches, result.report)
    with progress.stage("fusion", report["timings_s"]):
        # S_i once (MobileSAM is expensive), shared by the masks, the clouds and the pixel sets.
        result.segmentation = segmentation_masks(scene, config.fuse)
        result.fusion_masks = valid_masks(scene_out, depth_out, valid, config.fuse, result.segmentation)
        result.cloud = fuse(scene_out, depth_out, valid, config.fuse, result.segmentation)
    progress.log(f"fused cloud: {len(result.cloud.points)} points")
    result.pixel_sets = pixel_sets(scene, result.matched_masks, result.fusion_masks, result.segmentation,
                                   result.propagated_masks)
    # Reference clouds always come from the input scene: with free poses the refined poses are estimates.
    fm = evaluate_fused(result.cloud, scene, config.fuse)
    if fm is None:
        return
    report["metrics"]["fused"] = fm
    if config.fuse_unrefined and config.run_refinement:
        result.fusion_masks_unrefined = valid_masks(scene, result.depth_scaled, valid, config.fuse,
                                                    result.segmentation)
        result.cloud_unrefined = fuse(scene, result.depth_scaled, valid, config.fuse, result.segmentation)
        result.pixel_sets_unrefined = pixel_sets(scene, match_masks(valid, len(scene), scene.hw),
                                                 result.fusion_masks_unrefined, result.segmentation)
        report["metrics"]["fused_unrefined"] = evaluate_fused(result.cloud_unrefined, scene, config.fuse)
    cal = sigma_calibration(result.cloud, scene) if config.run_refinement else None
    if cal is not None:
        report.setdefault("uncertainty", {}).update(cal)


def _depth_metrics_stage(result: PipelineResult) -> None:
    """Depth metrics of every stage on the named pixel sets of the output cloud (the same pixels for every
    stage, so the stages compare like for like); the sets' meaning and sizes go to ``report['pixel_sets']``."""
    scene, sets, report = result.scene, result.pixel_sets, result.report
    report["pixel_sets"] = {**PIXEL_SET_DOC, "n_matched": _count(sets.matched), "n_fused": _count(sets.fused),
                            "n_fused_propagated": _count(sets.propagated),
                            "scored_on": "every stage on the sets of the output cloud"}
    poses = [v.T_world_cam for v in result.scene_refined.views]
    for name, dm in result.depth_stages().items():
        m = pixel_set_metrics(scene, dm, sets)
        if m is None:
            return
        # The scaled depth sits on the input poses, the refined stages on the refined ones.
        c = consistency_mm(scene, dm, result.matches, None if name == "scaled" else poses)
        report["metrics"][name] = {"consistency_mm": c, **m}


def _count(masks) -> int:
    return int(sum(int(np.count_nonzero(m)) for m in masks))
