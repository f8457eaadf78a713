"""``mg-factor compare-colmap``: ours vs COLMAP (sparse; dense with CUDA) on one user scene.

The scene is a COLMAP workspace (``images/`` + ``sparse/``) or a capture folder; writes compare.json and
compare.md (and our depth as a COLMAP dense workspace, fused by COLMAP's own ``stereo_fusion``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from mg_factor.apps.evaluate import stereo_frontend
from mg_factor.config import PipelineConfig
from mg_factor.errors import InputError
from mg_factor.evaluation import colmap_baseline as cb
from mg_factor.evaluation.report import finite, fmt
from mg_factor.io.atomic import atomic_write, write_json
from mg_factor.progress import Progress
from mg_factor.types import Scene


@dataclass(frozen=True)
class CompareConfig:
    """``mg-factor compare-colmap``: ours and COLMAP on one user scene."""

    frontend: str = "stereo"
    """Our front end: 'stereo' (rectified SGBM per pair, default) or 'mvs' (multi-view plane sweep), both
    weight-free (``mg_factor.frontends``)."""
    export_workspace: bool = True
    """Also write our refined depth maps as a COLMAP dense workspace (``OUT/colmap_workspace``) fused by
    COLMAP's own ``stereo_fusion`` (default True)."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """Pipeline settings."""
    sparse: cb.SparseBaselineConfig = field(default_factory=cb.SparseBaselineConfig)
    """COLMAP sparse baseline settings."""
    refine_poses: bool = False
    """Bundle-adjust the poses first (``ReconstructConfig.refine_poses``, default False). Both methods and the
    reference cloud then use the same (refined) poses; the per-pixel errors against sensor depth do not depend
    on the poses."""

    def __post_init__(self):
        if self.frontend not in ("stereo", "mvs"):
            raise InputError(f"CompareConfig: unknown front end '{self.frontend}', choose 'stereo' or 'mvs'")


def load_colmap_workspace(path) -> Scene:
    """A Scene from a COLMAP workspace (``images/`` + ``sparse/`` or ``sparse/0``; undistorted cameras)."""
    from mg_factor.io import colmap as cio
    path = Path(path)
    for model in (path / "sparse", path / "sparse" / "0", path):
        if (model / "cameras.bin").exists() or (model / "cameras.txt").exists():
            images = path / "images"
            if not images.is_dir():
                raise InputError(f"{path}: COLMAP workspace has a model in {model} but no images/ folder")
            return cio.reconstruction_to_scene(cio.read_colmap_model(model), images, path.name)
    raise InputError(f"{path}: not a COLMAP workspace (no sparse/cameras.bin, sparse/0/cameras.bin or cameras.bin)")


def is_colmap_workspace(path) -> bool:
    path = Path(path)
    return any((m / n).exists() for m in (path / "sparse", path / "sparse" / "0", path)
               for n in ("cameras.bin", "cameras.txt"))


def compare_colmap(scene: Scene, out_dir, config: CompareConfig = CompareConfig(),
                   progress: Optional[Progress] = None) -> dict:
    """Ours (``config.frontend`` + pipeline + refinement + fusion) vs COLMAP sparse (and dense with CUDA) on
    ``scene``. Scores against the views' reference depth when they have one; always reports the agreement
    between the clouds (distance of COLMAP's points to ours). Writes compare.json and compare.md."""
    from mg_factor.evaluation.cloud_metrics import nn_distances
    from mg_factor.fuse import gt_cloud, segmentation_masks
    from mg_factor.io import colmap as cio
    from mg_factor.pipeline import run_pipeline

    progress = progress or Progress()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pose_report = {"applied": False, "reason": "switched off"}
    if config.refine_poses:
        from mg_factor.apps.reconstruct import refine_scene_poses
        from mg_factor.frontends.pose_refine import PoseRefineConfig
        scene, pose_report = refine_scene_poses(scene, PoseRefineConfig(), progress, {})
    t = time.perf_counter()
    if config.frontend == "mvs":
        from mg_factor.frontends.mvs import run_mvs_frontend
        front = run_mvs_frontend(scene, progress=progress)
        preds, matches = front.predictions, front.correspondences
    else:
        preds, matches = stereo_frontend(scene, progress)
    t_front = time.perf_counter() - t
    res = run_pipeline(scene, preds, matches, config.pipeline, progress)
    refined, pts = res.depth_refined, res.cloud.points
    tim = res.report.get("timings_s", {})
    ours_rt = {"front_end": t_front, "aggregation": tim.get("aggregation"), "scale_recovery": tim.get("scale_recovery"),
               "refinement": tim.get("refinement"), "fusion": tim.get("fusion")}
    fcfg = config.pipeline.fuse
    sparse = cb.run_colmap_sparse(scene, config.sparse, work_dir=out_dir / "colmap_sparse", progress=progress)
    seg = segmentation_masks(scene, fcfg)
    sparse_seg = cb.segment_cloud(sparse, scene, seg)
    out: dict = {"scene": scene.name, "source": scene.source, "views": [v.name for v in scene.views],
                 "pose_refinement": pose_report,
                 "ours": {"frontend": config.frontend, "n_points": int(len(pts)), "timings_s": ours_rt},
                 "colmap_sparse": {"n_points": len(sparse_seg), "n_points_all": len(sparse), "timings_s": sparse.timings,
                                   **sparse.stats}}
    if len(pts) and len(sparse_seg):
        d = nn_distances(sparse_seg.points, pts)
        out["agreement"] = {"colmap_sparse_to_ours_median_mm": float(np.median(d) * 1000),
                            "colmap_sparse_within_5mm_of_ours": float(np.mean(d < 0.005))}
    if all(v.depth is not None for v in scene.views):
        ref = gt_cloud(scene, fcfg)
        out["ours"].update(cb.score_cloud(pts, ref))
        out["colmap_sparse"].update(cb.score_cloud(sparse_seg.points, ref))
        out["reference"] = "views' depth (exact)" if all(v.depth_is_exact for v in scene.views) else "sensor depth"
    dense_reason = cb.colmap_dense_unavailable()
    out["colmap_dense"] = ({"skipped": dense_reason} if dense_reason else
                           cb.evaluate_baseline(cb.run_colmap_dense(scene, sparse_config=config.sparse, progress=progress),
                                                scene, gt_cloud(scene, fcfg) if "reference" in out else pts, seg))
    if config.export_workspace:
        ws = cio.write_dense_workspace(scene, refined.depth, out_dir / "colmap_workspace")
        fused = cio.run_stereo_fusion(ws, scene=scene, output_ply=ws / "fused.ply")
        d = nn_distances(fused.points, pts) if len(pts) else np.full(len(fused), np.inf)
        out["colmap_fusion_of_our_depth"] = {"workspace": str(ws), "n_points": len(fused),
                                             "median_distance_to_ours_mm": float(np.median(d) * 1000)}
    write_json(out_dir / "compare.json", finite(out))
    L = [f"# ours vs COLMAP: {scene.name}", "", f"{len(scene)} views: {', '.join(out['views'])}", "",
         "| method | points | median acc. mm | compl. 5 mm | compl. 1 cm | F 5 mm |", "|---|---|---|---|---|---|"]
    for name in ("ours", "colmap_sparse"):
        m = out[name]
        L.append(f"| {name} | {m['n_points']} | {fmt(m.get('median_accuracy_mm', float('nan')))} | "
                 f"{fmt(m.get('completeness_5mm', float('nan')), 3)} | {fmt(m.get('completeness_1cm', float('nan')), 3)} | "
                 f"{fmt(m.get('fscore_5mm', float('nan')), 3)} |")
    if "skipped" in out["colmap_dense"]:
        L += ["", f"COLMAP dense skipped: {out['colmap_dense']['skipped']}"]
    if "agreement" in out:
        L += ["", f"COLMAP sparse points lie a median {out['agreement']['colmap_sparse_to_ours_median_mm']:.2f} mm "
                  f"from our cloud ({out['agreement']['colmap_sparse_within_5mm_of_ours']:.1%} within 5 mm)."]
    with atomic_write(out_dir / "compare.md", "w") as f:
        f.write("\n".join(L) + "\n")
    return out
