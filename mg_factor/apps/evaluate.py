"""``mg-factor evaluate``: the paper's experiments (§IV) on seeded synthetic scenes and real captures.

Writes into one folder:

* ``summary.json``: ``ablation`` = {none, A, B, AB}, ``ours`` (= AB), ``colmap_sparse`` (and
  ``colmap_dense`` or the reason it was skipped), each {chamfer_mm, fscore_5mm, completeness_5mm, ...}
  averaged over the synthetic scenes; ``view_sweep``; ``runtime_breakdown_s`` (median over runs);
  ``real`` (per real capture); ``checks`` (the claims below, measured); ``per_scene``.
* ``families`` (per simulator family: ablation incl. the pixel-set depth metrics, checks).
* ``ablation.csv``, ``families.csv``, ``view_sweep.csv``, ``runtime.csv``, ``per_scene.csv``.
* ``report.md`` with the tables and the figures (PNG): ablation bars, view-count sweep, runtime breakdown,
  ours vs COLMAP (metrics and clouds), per-view depth error maps, before/after-refinement consistency.

Ablation: (A) = triangulation-based scale recovery, replaced by the pose-alignment baseline when off
(``mg_factor.scale.pose_alignment_scales``); (B) = two-stage refinement (``mg_factor.refine``), skipped
when off. Every cell is fused with the same ``mg_factor.fuse.fuse`` and scored against the same
``gt_cloud`` (exact depth on synthetic scenes, sensor depth on real captures, same segmentation).
Front end: the MASt3R-like simulator on synthetic scenes, the rectified-stereo front end on real ones.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mg_factor.config import PipelineConfig
from mg_factor.errors import InputError, MGFactorError
from mg_factor.evaluation import colmap_baseline as cb
from mg_factor.evaluation.metrics import consistency_mm, pixel_set_metrics
from mg_factor.evaluation.report import METRIC_KEYS, finite, fmt, mean_metrics, mean_of, write_csv
from mg_factor.io.atomic import atomic_path, atomic_write, write_json
from mg_factor.progress import Progress
from mg_factor.types import Scene

CELLS = ("none", "A", "B", "AB")
"""Ablation cells: A = scale recovery (else pose alignment), B = refinement."""
HEADLINE = ("chamfer_mm", "fscore_5mm", "completeness_5mm")
STAGES = ("front_end", "aggregation", "scale_recovery", "refinement", "uncertainty", "fusion")
SET_STATS = ("median_abs_mm", "abs_rel", "acc_1cm", "n_pixels")
PIXEL_SET_KEYS = (tuple(f"{s}_{k}" for s in ("matched", "fused", "fused_propagated") for k in SET_STATS)
                  + ("fused_share_propagated", "gt_covered_share", "gt_covered_share_within_5mm",
                     "gt_covered_segmented_share", "gt_covered_table_share"))
"""Per-cell depth metrics on the named pixel sets (``mg_factor.evaluation.metrics``), flattened for the tables."""


@dataclass(frozen=True)
class EvaluateConfig:
    """What ``mg-factor evaluate`` runs. Defaults finish in a few minutes on 2 cores."""

    seeds: tuple = (0, 1, 2)
    """Synthetic scene seeds for the ablation and the COLMAP comparison (default 0, 1, 2)."""
    n_views: int = 5
    """Views per synthetic scene for the ablation (paper: 5)."""
    width: int = 512
    """Synthetic image width, pixels (default 512: MASt3R's working resolution, as in the demo; the default
    run takes about 2 minutes on 2 cores)."""
    height: int = 288
    """Synthetic image height, pixels (default 288)."""
    preset: str = "smooth"
    """Simulator preset: 'smooth' or 'pixel_noise' (default 'smooth'). Used when ``families`` is empty."""
    families: tuple = ()
    """Front-end error families (``mg_factor.frontends.simulator.FAMILIES`` or 'random', parameters drawn per
    seed as in ``mg-factor demo --family``), each run on every seed with its own ablation and pixel-set table
    (``summary['families']``); the first one also gives the headline tables, the sweep and the COLMAP
    comparison. Default () = ``preset`` only."""
    sweep_views: tuple = (2, 3, 4, 5, 6, 7, 8, 9)
    """View counts of the sweep (default 2..9)."""
    sweep_seeds: tuple = (0,)
    """Seeds of the sweep (default 0; the scene is rendered once with max(sweep_views) views and the first
    n views are used, so the curve varies only the view count)."""
    real_data: tuple = ()
    """Real capture folders (RGB-D sequences such as ../shared/data/tabletop_box), default none."""
    real_frames: tuple = (15, 25, 35, 45, 55)
    """Frame numbers used from each real sequence (default 15, 25, 35, 45, 55)."""
    real_long_side_px: int = 320
    """Working long side for real captures, pixels (default 320)."""
    colmap: bool = True
    """Run the COLMAP baselines (default True)."""
    grasps: bool = False
    """Also score each cell's cloud (and the ground-truth depth cloud) by grasp AP / precision@10: antipodal
    grasps, GraspNet-1Billion evaluation on the exact meshes (``mg_factor.evaluation.grasp_ap``; adds about
    10 s per cell on 2 cores). Default False."""
    figures: bool = True
    """Write the PNG figures (default True)."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """Aggregation / scale settings (``scale_source`` is set per ablation cell)."""
    sparse: cb.SparseBaselineConfig = field(default_factory=cb.SparseBaselineConfig)
    """COLMAP sparse baseline settings."""


# --------------------------------------------------------------------------- stage helpers
def _simulate(scene: Scene, family: str, seed: int):
    """(drawn family name, predictions, correspondences): the front end of ``mg-factor demo --family``,
    simulated predictions + the dense matcher; 'smooth' / 'pixel_noise' are the fixed presets."""
    from mg_factor.demo import synthetic_frontend
    from mg_factor.frontends.simulator import family_config

    name, sim = family_config(family, seed)
    return (name, *synthetic_frontend(scene, sim, seed))


def stereo_frontend(scene: Scene, progress: Progress):
    """The rectified-stereo front end with default settings: (predictions, correspondences)."""
    from mg_factor.frontends.stereo import StereoConfig, run_stereo_frontend
    res = run_stereo_frontend(scene, StereoConfig(), progress)
    return res.predictions, res.correspondences


def _metric_row(m: dict) -> dict:
    return {k: m.get(k, float("nan")) for k in METRIC_KEYS + PIXEL_SET_KEYS}


def _flat_pixel_sets(px: dict) -> dict:
    """``pixel_set_metrics`` output -> {matched_median_abs_mm, ..., gt_covered_share, ...}."""
    out = {f"{s}_{k}": px[s][k] for s in ("matched", "fused", "fused_propagated") for k in SET_STATS}
    out["fused_share_propagated"] = px["fused"]["share_propagated"]
    gt = px.get("gt_covered") or {}
    for k in ("share", "share_within_5mm", "segmented_share", "table_share"):
        if k in gt:
            out[f"gt_covered_{k}"] = gt[k]
    return out


# --------------------------------------------------------------------------- one scene
def evaluate_scene(scene: Scene, predictions, matches, front_end_s: float, config: EvaluateConfig,
                   progress: Progress, cells: Sequence[str] = CELLS, colmap: bool = True,
                   keep: bool = False, object_meshes=None) -> dict:
    """All ablation ``cells`` (and COLMAP sparse) on one scene; returns a JSON-ready dict.

    With ``keep`` the depth maps and clouds are returned under the key ``_arrays`` (for figures).
    With ``object_meshes`` (exact meshes) each cell also gets grasp AP keys and ``gt_grasps`` the upper bound.
    """
    from mg_factor.fuse import gt_cloud, segmentation_masks
    from mg_factor.pipeline import run_pipeline

    pipe = config.pipeline
    fcfg = pipe.fuse
    ref = gt_cloud(scene, fcfg)
    out: dict = {"scene": scene.name, "n_views": len(scene), "cells": {}, "timings_s": {}}
    arrays: dict = {"depth": {}, "cloud": {}, "sets": {}, "reference": ref}
    sources = sorted({("triangulation" if "A" in c else "pose_alignment") for c in cells})
    for source in sources:
        progress.log(f"{scene.name}: pipeline with scale source '{source}'")
        res = run_pipeline(scene, predictions, matches, replace(pipe, scale_source=source), progress)
        t = res.report.get("timings_s", {})
        want = [c for c in cells if ("A" in c) == (source == "triangulation")]
        for cell in want:
            # The pipeline already fused both the refined and the scaled depth: reuse its clouds.
            refined = "B" in cell
            depth = res.depth_refined if refined else res.depth_scaled
            pts = (res.cloud if refined else res.cloud_unrefined).points
            t_ref = t.get("refinement", 0.0) if refined else 0.0
            t_fuse = t.get("fusion", float("nan"))
            sets = res.pixel_sets if refined else res.pixel_sets_unrefined
            m = cb.score_cloud(pts, ref)
            m["consistency_mm"] = consistency_mm(scene, depth, res.matches)
            # Depth error on this cell's own cloud: its V_i, its matched pixels, its propagated part.
            px = pixel_set_metrics(scene, depth, sets) if sets is not None else None
            if px is not None:
                m.update(_flat_pixel_sets(px), pixel_sets=px)
            if object_meshes is not None:
                from mg_factor.evaluation.grasp_ap import cell_grasp_metrics
                m.update(cell_grasp_metrics(scene, object_meshes, res.cloud if refined else res.cloud_unrefined, depth))
            out["cells"][cell] = m
            arrays["depth"][cell], arrays["cloud"][cell], arrays["sets"][cell] = depth, pts, sets
            if cell == "AB" or (cell == cells[-1] and "AB" not in cells):
                out["timings_s"] = {"front_end": front_end_s, "aggregation": t.get("aggregation", float("nan")),
                                    "scale_recovery": t.get("scale_recovery", float("nan")),
                                    "refinement": t_ref, "fusion": t_fuse}
                if "uncertainty" in t:
                    out["timings_s"]["uncertainty"] = t["uncertainty"]
                out["timings_s"]["total_after_front_end"] = sum(v for k, v in out["timings_s"].items()
                                                                if k != "front_end" and np.isfinite(v))
        arrays.setdefault("matches", res.matches)
    if object_meshes is not None:
        from mg_factor.evaluation.grasp_ap import gt_grasp_metrics
        out["gt_grasps"] = gt_grasp_metrics(scene, object_meshes)
    if colmap:
        seg = segmentation_masks(scene, fcfg)
        try:
            sparse = cb.run_colmap_sparse(scene, config.sparse, progress=progress)
            out["colmap_sparse"] = cb.evaluate_baseline(sparse, scene, ref, seg)
            arrays["cloud"]["colmap_sparse"] = cb.segment_cloud(sparse, scene, seg).points
        except MGFactorError as e:
            out["colmap_sparse"] = {"failed": str(e), **cb.score_cloud(np.zeros((0, 3)), ref)}
        dense_reason = cb.colmap_dense_unavailable()
        if dense_reason:
            out["colmap_dense"] = {"skipped": dense_reason}
        else:
            dense = cb.run_colmap_dense(scene, sparse_config=config.sparse, progress=progress)
            out["colmap_dense"] = cb.evaluate_baseline(dense, scene, ref, seg)
    if keep:
        out["_arrays"] = arrays
    return out


# --------------------------------------------------------------------------- aggregation of runs
def _family_summary(rows: Sequence[dict]) -> dict:
    """Ablation (cloud metrics and the pixel-set depth metrics, mean over the family's scenes) and its checks."""
    from mg_factor.evaluation.grasp_ap import GRASP_KEYS

    ablation = {c: mean_metrics([r["cells"][c] for r in rows if c in r["cells"]], PIXEL_SET_KEYS + GRASP_KEYS)
                for c in CELLS}
    gt = [r["gt_grasps"] for r in rows if r.get("gt_grasps")]
    return {"ablation": ablation, "grasps_gt_depth_cloud": mean_metrics(gt, GRASP_KEYS) if gt else None, "seeds": [r["seed"] for r in rows], "drawn": [r["family"] for r in rows],
            "checks": _checks({"ablation": ablation}, []),
            "refined_chamfer_below_unrefined_every_seed": bool(all(
                r["cells"]["AB"]["chamfer_mm"] < r["cells"]["A"]["chamfer_mm"] for r in rows
                if "AB" in r["cells"] and "A" in r["cells"]))}


def _checks(summary: dict, sweep: list) -> dict:
    ab = summary["ablation"]
    c = {}
    try:
        c["ablation_order_chamfer"] = bool(ab["AB"]["chamfer_mm"] < ab["A"]["chamfer_mm"] < ab["none"]["chamfer_mm"])
        c["ablation_order_fscore"] = bool(ab["AB"]["fscore_5mm"] > ab["A"]["fscore_5mm"] > ab["none"]["fscore_5mm"])
        c["refinement_helps_with_scale_recovery"] = bool(ab["AB"]["chamfer_mm"] < ab["A"]["chamfer_mm"]
                                                         and ab["AB"]["fscore_5mm"] > ab["A"]["fscore_5mm"])
        c["refinement_helps_with_pose_alignment"] = bool(ab["B"]["chamfer_mm"] < ab["none"]["chamfer_mm"]
                                                         and ab["B"]["fscore_5mm"] > ab["none"]["fscore_5mm"])
    except KeyError:
        pass
    # Accuracy as cloud_metrics defines it (mean distance to the reference); the median is listed too.
    pairs = [("", summary.get("ours", {}), summary.get("colmap_sparse", {}))]
    pairs += [(f"real_{name}_", r.get("ours", {}), r.get("colmap_sparse", {})) for name, r in summary.get("real", {}).items()]
    for pre, ours, col in pairs:
        if not (ours and col and "accuracy_mm" in ours and "accuracy_mm" in col):
            continue
        c[pre + "ours_accuracy_mm"] = ours["accuracy_mm"]
        c[pre + "colmap_sparse_accuracy_mm"] = col["accuracy_mm"]
        c[pre + "ours_median_accuracy_mm"] = ours.get("median_accuracy_mm")
        c[pre + "colmap_sparse_median_accuracy_mm"] = col.get("median_accuracy_mm")
        c[pre + "ours_at_least_as_accurate_as_colmap_sparse"] = bool(ours["accuracy_mm"] <= col["accuracy_mm"])
        c[pre + "completeness_5mm_ratio_ours_over_colmap"] = (ours["completeness_5mm"] / col["completeness_5mm"]
                                                              if col.get("completeness_5mm", 0) > 0 else float("inf"))
    comp = {r["n_views"]: r["completeness_5mm"] for r in sweep}
    ks = [k for k in sorted(comp) if 2 <= k <= 5]
    if len(ks) >= 2:
        c["sweep_completeness_monotone_2_to_5"] = bool(all(comp[a] <= comp[b] for a, b in zip(ks, ks[1:])))
    return c


# --------------------------------------------------------------------------- figures
def _plots(out_dir: Path, summary: dict, sweep: list, first: Optional[dict], progress: Progress) -> dict:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = {}

    def save(fig, name):
        with atomic_path(out_dir / name) as p:
            fig.savefig(p, dpi=110, bbox_inches="tight", format="png")
        plt.close(fig)
        figs[name.removesuffix(".png")] = name

    ab = summary["ablation"]
    fig, axes = plt.subplots(1, 3, figsize=(11, 3))
    for ax, key in zip(axes, HEADLINE):
        vals = [ab.get(c, {}).get(key, np.nan) for c in CELLS]
        ax.bar(["none", "A", "B", "A+B"], vals, color=["#bbb", "#7aa", "#a97", "#369"])
        ax.set_title(key)
    fig.suptitle("Ablation: (A) scale recovery, (B) refinement (mean over synthetic scenes)")
    save(fig, "ablation.png")

    if sweep:
        n = [r["n_views"] for r in sweep]
        fig, axes = plt.subplots(1, 3, figsize=(11, 3))
        axes[0].plot(n, [r["completeness_5mm"] for r in sweep], "o-", label="completeness 5 mm")
        axes[0].plot(n, [r["fscore_5mm"] for r in sweep], "s-", label="F-score 5 mm")
        axes[0].legend(); axes[0].set_xlabel("views")
        axes[1].plot(n, [r["chamfer_mm"] for r in sweep], "o-"); axes[1].set_title("Chamfer (mm)")
        axes[1].set_xlabel("views")
        axes[2].plot(n, [r["runtime_s"] for r in sweep], "o-"); axes[2].set_title("runtime after front end (s)")
        axes[2].set_xlabel("views")
        save(fig, "view_sweep.png")

    rt = summary.get("runtime_breakdown_s", {})
    if rt:
        fig, ax = plt.subplots(figsize=(6, 3))
        ks = [k for k in STAGES if k in rt]
        ax.barh(ks, [rt[k] for k in ks])
        ax.set_xlabel("seconds (median over runs)")
        ax.invert_yaxis()
        save(fig, "runtime.png")

    if summary.get("colmap_sparse", {}).get("n_scenes"):
        fig, axes = plt.subplots(1, 3, figsize=(11, 3))
        for ax, key in zip(axes, ("median_accuracy_mm", "completeness_5mm", "fscore_5mm")):
            ax.bar(["ours", "COLMAP sparse"], [summary["ours"].get(key, np.nan), summary["colmap_sparse"].get(key, np.nan)],
                   color=["#369", "#c63"])
            ax.set_title(key)
        save(fig, "ours_vs_colmap.png")

    if first is not None and "_arrays" in first:
        arr = first["_arrays"]
        clouds = [("reference", arr["reference"]), ("ours (A+B)", arr["cloud"].get("AB")),
                  ("COLMAP sparse", arr["cloud"].get("colmap_sparse"))]
        clouds = [(n, c) for n, c in clouds if c is not None]
        fig, axes = plt.subplots(1, len(clouds), figsize=(4 * len(clouds), 3.6), sharex=True, sharey=True)
        for ax, (name, c) in zip(np.atleast_1d(axes), clouds):
            sub = c[:: max(1, len(c) // 20000)]
            ax.scatter(sub[:, 0], sub[:, 1], s=0.3 if len(c) > 2000 else 3, c=sub[:, 2], cmap="viridis")
            ax.set_title(f"{name}: {len(c)} points")
            ax.set_aspect("equal")
        save(fig, "clouds_top_view.png")
        scene = arr["scene"]
        from mg_factor.evaluation.plots import plot_depth_errors
        stages = {k: arr["depth"][k] for k in ("A", "AB") if k in arr["depth"]}
        stages = {("scaled (A)" if k == "A" else "refined (A+B)"): v for k, v in stages.items()}
        # Both columns on the sets of the A+B cloud (the output), as in the demo's report.json.
        p = plot_depth_errors(scene, stages, arr["sets"]["AB"], out_dir / "depth_errors.png") if "AB" in arr["sets"] \
            else None
        if p is not None:
            figs["depth_errors"] = Path(p).name
        if "A" in arr["depth"] and "AB" in arr["depth"]:
            from mg_factor.evaluation.plots import consistency_figure
            save(consistency_figure(scene, arr["depth"]["A"], arr["depth"]["AB"], arr["matches"]), "consistency.png")
    return figs


def _ablation_table(ablation: dict) -> list:
    """Markdown rows: per ablation cell, the cloud metrics and the correspondence consistency."""
    L = ["| | scale recovery (A) | refinement (B) | Chamfer mm | F 5 mm | compl. 5 mm | compl. 1 cm | "
         "median acc. mm | consistency mm |", "|---|---|---|---|---|---|---|---|---|"]
    for c in CELLS:
        m = ablation.get(c, {})
        L.append(f"| {c} | {'x' if 'A' in c else '-'} | {'x' if 'B' in c else '-'} | {fmt(m.get('chamfer_mm'))} | "
                 f"{fmt(m.get('fscore_5mm'), 3)} | {fmt(m.get('completeness_5mm'), 3)} | "
                 f"{fmt(m.get('completeness_1cm'), 3)} | {fmt(m.get('median_accuracy_mm'))} | "
                 f"{fmt(m.get('consistency_mm'))} |")
    return L


def _pixel_set_table(ablation: dict, title: str = "Depth error on the pixel sets (mean over synthetic scenes)") -> list:
    """Markdown rows: per ablation cell, depth error on matched / fused / fused_propagated and gt_covered."""
    L = [f"### {title}", "",
         "Each cell on its own cloud: matched = pixels holding a depth variable, fused = V_i (the pixels in the "
         "cloud), fused_propagated = fused pixels without a variable (dilation / propagation), gt_covered = share "
         "of ground-truth object and table pixels in V_i (objects = inside the segmentation; the default "
         "segmentation leaves the table out of the cloud).", "",
         "| | matched median mm | matched acc. 1 cm | fused median mm | fused acc. 1 cm | share propagated | "
         "propagated median mm | gt_covered | gt_covered within 5 mm | gt_covered objects | gt_covered table |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in CELLS:
        m = ablation.get(c, {})
        L.append(f"| {c} | {fmt(m.get('matched_median_abs_mm'))} | {fmt(m.get('matched_acc_1cm'), 3)} | "
                 f"{fmt(m.get('fused_median_abs_mm'))} | {fmt(m.get('fused_acc_1cm'), 3)} | "
                 f"{fmt(m.get('fused_share_propagated'), 3)} | {fmt(m.get('fused_propagated_median_abs_mm'))} | "
                 f"{fmt(m.get('gt_covered_share'), 3)} | {fmt(m.get('gt_covered_share_within_5mm'), 3)} | "
                 f"{fmt(m.get('gt_covered_segmented_share'), 3)} | {fmt(m.get('gt_covered_table_share'), 3)} |")
    return L + [""]


def _markdown(summary: dict, figs: dict) -> str:
    L = ["# mg-factor evaluation", ""]
    cfg = summary["config"]
    fams = list(summary["families"])
    L += [f"Synthetic scenes: seeds {cfg['seeds']}, {cfg['n_views']} views at {cfg['width']}x{cfg['height']}, "
          f"simulator {'families' if cfg['families'] else 'preset'} {', '.join(repr(f) for f in fams)} (headline "
          f"tables: '{fams[0]}'). Metrics against exact depth under the fusion segmentation; "
          "accuracy = distance of estimated points to the reference, completeness = share of reference "
          "points within 5 mm / 1 cm of the estimate.", ""]
    L += [f"## Ablation (mean over synthetic scenes, family '{fams[0]}')", ""] + _ablation_table(summary["ablation"])
    L += ["", "Without (A) the per-view scale comes from the pose-alignment baseline.", ""]
    L += _pixel_set_table(summary["ablation"])
    if "grasp_ap" in summary["ablation"].get("AB", {}):
        from mg_factor.evaluation.grasp_ap import grasp_table_md
        L += grasp_table_md(summary["ablation"], summary["families"][fams[0]].get("grasps_gt_depth_cloud"))
    if len(fams) > 1:
        L += ["## Simulator families", "",
              "Each family on the same seeds and scenes; where refinement (B) loses, the table shows it.", ""]
        for f, fs in summary["families"].items():
            drawn = sorted(set(fs["drawn"]))
            L += [f"### {f}" + (f" (drawn: {', '.join(drawn)})" if drawn != [f] else ""), ""]
            L += _ablation_table(fs["ablation"])
            L += ["", f"Refined Chamfer below unrefined (AB < A) on every seed: "
                      f"{fmt(fs['refined_chamfer_below_unrefined_every_seed'])}.", ""]
            L += _pixel_set_table(fs["ablation"], f"{f}: depth error on the pixel sets")
    if "ablation" in figs:
        L += ["![ablation](ablation.png)", ""]
    L += ["## Ours vs COLMAP (same views, same poses, same reference)", "",
          "| method | points | median acc. mm | mean acc. mm | precision 5 mm | compl. 5 mm | compl. 1 cm | F 5 mm | runtime s |",
          "|---|---|---|---|---|---|---|---|---|"]
    for name, key in (("ours (A+B)", "ours"), ("COLMAP sparse", "colmap_sparse"), ("COLMAP dense", "colmap_dense")):
        m = summary.get(key, {})
        if "skipped" in m:
            L.append(f"| {name} | skipped: {m['skipped']} | | | | | | | |")
            continue
        L.append(f"| {name} | {fmt(m.get('n_points'), 0)} | {fmt(m.get('median_accuracy_mm'))} | "
                 f"{fmt(m.get('accuracy_mm'))} | {fmt(m.get('precision_5mm'), 3)} | {fmt(m.get('completeness_5mm'), 3)} | "
                 f"{fmt(m.get('completeness_1cm'), 3)} | {fmt(m.get('fscore_5mm'), 3)} | {fmt(m.get('runtime_s'))} |")
    ch = summary.get("checks", {})
    if "completeness_5mm_ratio_ours_over_colmap" in ch:
        L += ["", f"Ours: mean accuracy {fmt(ch['ours_accuracy_mm'])} mm (median {fmt(ch['ours_median_accuracy_mm'])}) "
                  f"vs COLMAP sparse {fmt(ch['colmap_sparse_accuracy_mm'])} mm (median "
                  f"{fmt(ch['colmap_sparse_median_accuracy_mm'])}), at {fmt(ch['completeness_5mm_ratio_ours_over_colmap'], 1)}x "
                  "its completeness (5 mm). Runtime of ours excludes the front end (simulated here; MASt3R in the paper)."]
    for f in ("ours_vs_colmap", "clouds_top_view"):
        if f in figs:
            L += ["", f"![{f}]({figs[f]})"]
    if summary.get("real"):
        L += ["", "## Real captures (sensor depth as reference)", "",
              "| capture | method | points | median acc. mm | compl. 5 mm | compl. 1 cm | F 5 mm | runtime s |",
              "|---|---|---|---|---|---|---|---|"]
        for name, r in summary["real"].items():
            if "failed" in r:
                L.append(f"| {name} | failed: {r['failed']} | | | | | | |")
                continue
            for meth in ("ours", "colmap_sparse"):
                m = r.get(meth, {})
                L.append(f"| {name} | {meth} | {fmt(m.get('n_points'), 0)} | {fmt(m.get('median_accuracy_mm'))} | "
                         f"{fmt(m.get('completeness_5mm'), 3)} | {fmt(m.get('completeness_1cm'), 3)} | "
                         f"{fmt(m.get('fscore_5mm'), 3)} | {fmt(m.get('runtime_s'))} |")
    L += ["", "## View-count sweep", "", "| views | Chamfer mm | F 5 mm | compl. 5 mm | runtime s |", "|---|---|---|---|---|"]
    for r in summary.get("view_sweep", []):
        L.append(f"| {r['n_views']} | {fmt(r['chamfer_mm'])} | {fmt(r['fscore_5mm'], 3)} | "
                 f"{fmt(r['completeness_5mm'], 3)} | {fmt(r['runtime_s'])} |")
    if "view_sweep" in figs:
        L += ["", "![view sweep](view_sweep.png)"]
    L += ["", "## Runtime breakdown (median over runs, seconds)", "", "| stage | s |", "|---|---|"]
    for k, v in summary.get("runtime_breakdown_s", {}).items():
        L.append(f"| {k} | {fmt(v, 3)} |")
    if "runtime" in figs:
        L += ["", "![runtime](runtime.png)"]
    for f, title in (("depth_errors", "Per-view depth error on the pixel sets of the A+B cloud (first scene)"),
                     ("consistency", "Multi-view consistency before / after refinement (first scene)")):
        if f in figs:
            L += ["", f"## {title}", "", f"![{f}]({figs[f]})"]
    L += ["", "## Checks", "", "| check | value |", "|---|---|"]
    for k, v in ch.items():
        L.append(f"| {k} | {fmt(v)} |")
    L.append("")
    return "\n".join(L)


# --------------------------------------------------------------------------- entry point
def _synthetic(seed: int, n_views: int, config: EvaluateConfig):
    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
    return make_tabletop_scene(seed, SyntheticSceneConfig(n_views=n_views, width=config.width, height=config.height))


def _subscene(scene: Scene, n: int) -> Scene:
    return Scene(f"{scene.name}_{n}views", scene.views[:n], scene.source)


def run_evaluation(out_dir, config: EvaluateConfig = EvaluateConfig(), progress: Optional[Progress] = None) -> dict:
    """Run everything, write the report folder, return the summary (also ``summary.json``)."""
    progress = progress or Progress()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not config.seeds:
        raise InputError("evaluate: at least one synthetic seed is needed")
    t_start = time.perf_counter()
    groups = tuple(config.families) or (config.preset,)
    # One rendering per seed: the families differ only in the front end's errors, not in the scene.
    scenes = {seed: _synthetic(seed, config.n_views, config) for seed in config.seeds}
    by_family, first = {}, None
    for g, family in enumerate(groups):
        rows = by_family.setdefault(family, [])
        for k, seed in enumerate(config.seeds):
            progress.log(f"ablation: family '{family}', scene {k + 1}/{len(config.seeds)} (seed {seed})")
            syn = scenes[seed]
            t = time.perf_counter()
            drawn, preds, matches = _simulate(syn.scene, family, seed)
            # COLMAP sees only the images, which every family shares: run it with the first family only.
            r = evaluate_scene(syn.scene, preds, matches, time.perf_counter() - t, config, progress,
                               colmap=config.colmap and g == 0, keep=(g == 0 and k == 0 and config.figures),
                               object_meshes=syn.object_meshes if config.grasps else None)
            r.update(seed=seed, family=drawn)
            if "_arrays" in r:
                r["_arrays"]["scene"] = syn.scene
                first = r
            rows.append(r)
    per_scene = by_family[groups[0]]

    summary: dict = {"config": {k: v for k, v in asdict(config).items() if k not in ("pipeline", "sparse")}}
    summary["families"] = {f: _family_summary(rows) for f, rows in by_family.items()}
    summary["ablation"] = summary["families"][groups[0]]["ablation"]
    summary["ours"] = dict(summary["ablation"]["AB"])
    summary["ours"]["runtime_s"] = mean_of([r["timings_s"] for r in per_scene], "total_after_front_end")
    if config.colmap:
        # A scene where COLMAP triangulates nothing counts with zero completeness / F-score (distances n/a).
        summary["colmap_sparse"] = mean_metrics([r["colmap_sparse"] for r in per_scene])
        summary["colmap_sparse"]["n_failed"] = sum("failed" in r["colmap_sparse"] for r in per_scene)
        dense = [r["colmap_dense"] for r in per_scene]
        summary["colmap_dense"] = dense[0] if "skipped" in dense[0] else mean_metrics(dense)

    sweep, runs_timings = [], [r["timings_s"] for r in per_scene]
    for seed in config.sweep_seeds:
        if not config.sweep_views:
            break
        syn = _synthetic(seed, max(config.sweep_views), config)
        for n in config.sweep_views:
            progress.log(f"view sweep: seed {seed}, {n} views")
            sc = _subscene(syn.scene, n)
            t = time.perf_counter()
            _, preds, matches = _simulate(sc, groups[0], seed)
            r = evaluate_scene(sc, preds, matches, time.perf_counter() - t, config, progress, cells=("AB",),
                               colmap=False)
            runs_timings.append(r["timings_s"])
            sweep.append({"seed": seed, "n_views": n, **{k: r["cells"]["AB"][k] for k in HEADLINE},
                          "runtime_s": r["timings_s"].get("total_after_front_end", float("nan"))})
    summary["view_sweep"] = [
        {"n_views": n, **{k: mean_of([s for s in sweep if s["n_views"] == n], k) for k in HEADLINE + ("runtime_s",)}}
        for n in config.sweep_views] if sweep else []
    summary["runtime_breakdown_s"] = {k: float(np.median([t[k] for t in runs_timings if k in t]))
                                      for k in STAGES if any(k in t for t in runs_timings)}

    summary["real"] = {}
    for root in config.real_data:
        summary["real"][Path(root).name] = _evaluate_real(Path(root), config, progress)

    summary["checks"] = _checks(summary, summary["view_sweep"])
    summary["per_scene"] = [{k: v for k, v in r.items() if k != "_arrays"} for rows in by_family.values()
                            for r in rows]
    summary["wall_time_s"] = time.perf_counter() - t_start

    figs = _plots(out_dir, summary, summary["view_sweep"], first, progress) if config.figures else {}
    summary["figures"] = figs
    write_csv(out_dir / "ablation.csv", [{"cell": c, **summary["ablation"][c]} for c in CELLS])
    write_csv(out_dir / "view_sweep.csv", summary["view_sweep"])
    write_csv(out_dir / "runtime.csv", [{"stage": k, "median_s": v} for k, v in summary["runtime_breakdown_s"].items()])
    write_csv(out_dir / "families.csv", [{"family": f, "cell": c, **fs["ablation"][c]}
                                         for f, fs in summary["families"].items() for c in CELLS])
    write_csv(out_dir / "per_scene.csv", [{"scene": r["scene"], "family": r["family"], "cell": c, **_metric_row(m)}
                                     for r in summary["per_scene"] for c, m in r["cells"].items()]
         + [{"scene": r["scene"], "family": r["family"], "cell": "colmap_sparse", **_metric_row(r["colmap_sparse"])}
            for r in summary["per_scene"] if "colmap_sparse" in r])
    with atomic_write(out_dir / "report.md", "w") as f:
        f.write(_markdown(summary, figs))
    write_json(out_dir / "summary.json", finite(summary))
    progress.log(f"evaluation done in {summary['wall_time_s']:.1f}s: {out_dir / 'report.md'}")
    return summary


def _evaluate_real(root: Path, config: EvaluateConfig, progress: Progress) -> dict:
    from mg_factor.datasets.base import LoaderConfig, open_capture
    try:
        # GraspNet: both cameras, so each view id has a short-baseline RealSense/Kinect stereo partner (the
        # sample's two view ids alone are 57 deg apart, too wide for rectified stereo).
        loader = open_capture(root, "auto", camera="both", loader=LoaderConfig(long_side_px=config.real_long_side_px))
        frames = [f for f in config.real_frames if f in set(loader.view_ids())] or None
        scene = loader.load(frames)
        progress.log(f"real capture {root.name}: {len(scene)} views, stereo front end")
        t = time.perf_counter()
        preds, matches = stereo_frontend(scene, progress)
        r = evaluate_scene(scene, preds, matches, time.perf_counter() - t, config, progress, cells=("AB",),
                           colmap=config.colmap)
    except MGFactorError as e:
        return {"failed": str(e)}
    ours = dict(r["cells"]["AB"], runtime_s=r["timings_s"].get("total_after_front_end"),
                front_end_s=r["timings_s"].get("front_end"))
    return {"views": [v.name for v in scene.views], "ours": ours, "colmap_sparse": r.get("colmap_sparse", {}),
            "colmap_dense": r.get("colmap_dense", {})}
