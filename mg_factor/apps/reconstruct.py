"""``mg-factor reconstruct``: a real capture (GraspNet scene or RGB-D sequence) -> depth maps, fused cloud,
report.json.

Sensor depth, when the capture has it, is used only for the metrics (never by the estimator).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

from mg_factor.config import PipelineConfig
from mg_factor.errors import InputError
from mg_factor.frontends.mvs import MVSConfig
from mg_factor.frontends.pose_refine import PoseRefineConfig
from mg_factor.frontends.stereo import StereoConfig
from mg_factor.pipeline import PipelineResult
from mg_factor.progress import Progress
from mg_factor.types import Scene


@dataclass(frozen=True)
class ReconstructConfig:
    """What ``mg-factor reconstruct`` loads and runs (the CLI options, one field each)."""

    format: str = "auto"
    """Capture layout: 'auto' (detect, default), 'graspnet' or 'rgbd-sequence'."""
    camera: str = "realsense"
    """GraspNet camera: 'realsense' (default), 'kinect' or 'both'."""
    view_ids: Optional[tuple] = None
    """View / frame ids to load; None (default): ``n_views`` coverage-sampled views."""
    n_views: int = 5
    """Number of coverage-sampled views when ``view_ids`` is None (default 5)."""
    seed: int = 0
    """View-sampling seed (default 0)."""
    long_side_px: Optional[int] = 512
    """Working resolution, long side in pixels (default 512)."""
    frontend: str = "stereo"
    """'stereo' (rectified SGBM, default), 'mvs' (multi-view plane sweep, ``mg_factor.frontends.mvs``) or
    'mast3r' (a prediction file, ``predictions``)."""
    predictions: Optional[str] = None
    """MASt3R prediction file or folder for frontend 'mast3r' (docs/mast3r_format.md). Default None."""
    stereo: StereoConfig = field(default_factory=StereoConfig)
    """Stereo front-end settings."""
    mvs: MVSConfig = field(default_factory=MVSConfig)
    """Multi-view stereo front-end settings (frontend 'mvs')."""
    refine_poses: bool = False
    """Bundle-adjust the capture's poses on SIFT tracks before the front end (``mg_factor.frontends.pose_refine``;
    default False: the poses as given). It keeps the supplied poses, with the reason in report.json
    ``pose_refinement``, when the matches do not connect every view or the reprojection error does not drop.
    Measured on tabletop_box at 512 px: epipolar error of the verified matches 0.35-2.6 px -> 0.2-0.45 px; with
    the multi-view stereo (5 views) the refined median against sensor depth on the matched / fused pixels drops
    from 4.85 / 5.28 to 3.68 / 3.92 mm (fused precision @ 5 mm 0.78 -> 0.85). With SGBM (8 views) the
    refined median stays where it was, 4.67 -> 4.65 mm, and the supplied poses are the ones consistent with the
    sensor depth (cross-view sensor disagreement 2.64 mm with them, 2.84 mm with the refined poses), so it is
    not the default (README, Real captures)."""
    pose_refine: PoseRefineConfig = field(default_factory=PoseRefineConfig)
    """Settings of the pose refinement."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """Everything after the front end."""


def run_reconstruct(scene_path, config: ReconstructConfig = ReconstructConfig(),
                    progress: Optional[Progress] = None) -> PipelineResult:
    """Load the capture, run the front end and the pipeline; the report gains capture / front-end metrics."""
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids
    from mg_factor.frontends.stereo import run_stereo_frontend, stereo_report
    from mg_factor.pipeline import run_pipeline

    t0 = time.perf_counter()
    progress = progress or Progress(quiet=True)
    loader = open_capture(scene_path, config.format, config.camera, LoaderConfig(long_side_px=config.long_side_px))
    ids = None if config.view_ids is None else list(config.view_ids)
    ids = choose_view_ids(loader, ids, config.n_views, config.seed)
    scene = loader.load(ids)
    progress.log(f"loaded {len(scene)} views of {scene.name} at {scene.hw[1]}x{scene.hw[0]}: "
                 f"{', '.join(v.name for v in scene.views)}")
    timings = {}
    pose_report = None
    if config.refine_poses:
        scene, pose_report = refine_scene_poses(scene, config.pose_refine, progress, timings)
    pcfg = config.pipeline
    if config.frontend == "mast3r":
        preds, matches, frontend_report = _mast3r_frontend(config, scene, pcfg, progress, timings)
    elif config.frontend == "mvs":
        from mg_factor.frontends.mvs import mvs_report, run_mvs_frontend
        with progress.stage("mvs_frontend", timings):
            fr = run_mvs_frontend(scene, config.mvs, progress)
        preds, matches, frontend_report = fr.predictions, fr.correspondences, mvs_report(scene, fr)
    else:
        with progress.stage("stereo_frontend", timings):
            fr = run_stereo_frontend(scene, config.stereo, progress)
        preds, matches, frontend_report = fr.predictions, fr.correspondences, stereo_report(scene, fr)
    result = run_pipeline(scene, preds, matches, pcfg, progress=progress)
    if config.frontend == "mvs":
        from mg_factor.frontends.mvs import add_scale_diagnostics
        add_scale_diagnostics(frontend_report, scene, result.scale_result)
    table_world = type(loader).__name__ == "GraspNetLoader"  # GraspNet's world is the table frame
    real_capture_metrics(result, pcfg, table_world)
    from mg_factor.demo import exact_truth_report

    exact_truth_report(result)  # exact depth (sequence.json): matching accuracy as in the demo report
    exact = all(v.depth is not None and v.depth_is_exact for v in scene.views)
    result.report["timings_s"] = {**timings, **result.report["timings_s"], "total": time.perf_counter() - t0}
    result.report["capture"] = {"path": str(loader.root), "format": type(loader).__name__, "camera": config.camera,
                                "view_ids": [str(i) for i in ids], "depth_reference": "exact" if exact else "sensor depth (not exact)",
                                "world_frame": "table (z up, table top at z = 0)" if table_world else "capture"}
    result.report["frontend"] = frontend_report
    result.report["pose_refinement"] = pose_report if pose_report is not None else {"applied": False,
                                                                                     "reason": "switched off"}
    return result


def refine_scene_poses(scene: Scene, config: PoseRefineConfig, progress: Progress, timings: dict):
    """``scene`` with bundle-adjusted poses (or as it was, with the reason) and the JSON-ready report."""
    from mg_factor.frontends.pose_refine import refine_poses, with_refined_poses

    with progress.stage("pose_refinement", timings):
        pr = refine_poses(scene, config)
    if pr.applied:
        progress.log(f"poses refined on {pr.n_tracks} feature tracks: reprojection {pr.reproj_before_px:.2f} -> "
                     f"{pr.reproj_after_px:.2f} px, largest move {max(pr.rotation_change_deg):.2f} deg / "
                     f"{1000 * max(pr.translation_change_m):.1f} mm")
    else:
        progress.log(f"poses not refined: {pr.reason}")
    return with_refined_poses(scene, pr), pr.as_dict()


def reconstruct(scene_path, out_dir, config: ReconstructConfig = ReconstructConfig(),
                progress: Optional[Progress] = None) -> PipelineResult:
    """``run_reconstruct``, then write the output folder (report.json last)."""
    from mg_factor.demo import write_demo_outputs

    result = run_reconstruct(scene_path, config, progress)
    write_demo_outputs(result, Path(out_dir))
    return result


def _mast3r_frontend(config: ReconstructConfig, scene: Scene, pcfg: PipelineConfig, progress: Progress,
                     timings: dict):
    """Predictions from a MASt3R prediction file (docs/mast3r_format.md), matched by the dense matcher."""
    from mg_factor.frontends.mast3r import load_predictions
    from mg_factor.frontends.matching import MatchingConfig, match_predictions

    if not config.predictions:
        raise InputError("--frontend mast3r needs --predictions FILE (written by 'mg-factor mast3r-infer')")
    pset = load_predictions(config.predictions, scene)
    if tuple(pset.spec.work_hw) != tuple(scene.hw):
        raise InputError(f"{config.predictions}: predictions are at {pset.spec.work_hw[1]}x{pset.spec.work_hw[0]} "
                         f"but the views were loaded at {scene.hw[1]}x{scene.hw[0]}; pass --long-side to match")
    with progress.stage("matching", timings):
        matches = match_predictions(pset.predictions, MatchingConfig(tau_Q=pcfg.aggregate.tau_q))
    return list(pset.predictions), matches, {"frontend": "mast3r", "predictions": str(config.predictions),
                                              "n_pairs": len(pset.predictions)}


def real_capture_metrics(result: PipelineResult, config: PipelineConfig, table_world: bool) -> None:
    """Add to ``report['metrics']`` what sensor depth and labels allow beyond the pipeline's metrics:

    * ``confident_pixels``: depth metrics of the scaled / Stage I / refined depth on the matched pixels whose
      aggregated stereo confidence passes tau_C (the fusion pixels before segmentation); the default metrics
      use every matched pixel, including ones where the stereo depth is only a hole-filled placeholder.
    * ``table_plane`` (labelled captures with the table as world frame, i.e. GraspNet): distance to z = 0 of
      the refined depth's points on table pixels of the fusion mask with segmentation 'all' (fusion's default
      keeps objects only); see ``table_plane_residual``. ``table_plane_scaled``: the same before refinement.
    """
    from mg_factor.evaluation.metrics import depth_metrics, table_plane_residual
    from mg_factor.fuse import valid_masks

    scene, metrics = result.scene, result.report["metrics"]
    if all(v.depth is None for v in scene.views):
        return
    conf_masks = [m & (c > config.fuse.tau_c) for m, c in zip(result.matched_masks, result.depth_scaled.conf)]
    stages = {"scaled": result.depth_scaled, "stage1": result.depth_stage1, "refined": result.depth_refined}
    metrics["confident_pixels"] = {k: depth_metrics(scene, d, result.matches, conf_masks)
                                   for k, d in stages.items() if d is not None}
    metrics["confident_pixels"]["pixels"] = f"matched and C_hat > tau_C = {config.fuse.tau_c:g}"
    unc = getattr(result, "uncertainty", None)
    if unc is not None and result.pixel_sets is not None:
        from mg_factor.evaluation.metrics import sensor_noise_calibration
        cal = sensor_noise_calibration(scene, result.depth_refined, unc.sigma_depth, result.matches,
                                       result.pixel_sets.fused)
        if cal is not None:
            cal["pixels"] = "fused"
            result.report.setdefault("uncertainty", {})["sensor_calibration"] = cal
    labelled = all(v.instance_ids is not None for v in scene.views)
    if labelled and table_world:
        fmask = valid_masks(result.scene_refined, result.depth_refined, result.matches,
                            replace(config.fuse, segmentation="all"))
        poses = [v.T_world_cam for v in result.scene_refined.views]
        metrics["table_plane"] = table_plane_residual(scene, result.depth_refined, fmask, T_world_cam=poses)
        metrics["table_plane_scaled"] = table_plane_residual(scene, result.depth_scaled, fmask)
        if metrics["table_plane"] is not None:
            metrics["table_plane"]["pixels"] = ("label 0 with sensor point within 3 cm of z = 0, in the fusion mask "
                                                "with segmentation 'all'; refined depth")
