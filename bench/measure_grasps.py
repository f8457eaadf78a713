"""Grasp AP on synthetic scenes: ground-truth depth cloud vs the ablation cells none / A / B / AB, COLMAP
sparse, sigma filtering / ranking, and a view-count sweep.

    python bench/measure_grasps.py --out DIR [--seeds 0 1 2 3 4] [--families smooth pixel_noise]
                                   [--sweep-views 2 3 4 5 6 7 8 9] [--sweep-seeds 0] [--no-colmap]
                                   [--detector antipodal|contact-graspnet] [--gt-only]

``--detector contact-graspnet`` scores the learned detector (extra 'cgn') instead of the antipodal one;
``--gt-only`` evaluates the ground-truth depth cloud alone (no pipeline runs, no figure).

Per family (simulator preset / error family) and seed, two pipeline runs (scale source triangulation = A
on, pose alignment = A off), each with refinement (B) and the unrefined fusion of the same depth, give the
four cells: AB = refined cloud, A = unrefined cloud (triangulation), B and none likewise with pose
alignment. Every cloud is scored with ``mg_factor.evaluation.grasp_ap.clouds_grasp_ap``. Results (written
after every scene, so a partial run keeps what it measured): DIR/grasp_ap.json (per scene and means),
DIR/grasp_ap.md (tables), DIR/grasp_ap_vs_views.png, DIR/grasps_kept_rejected.png.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mg_factor.config import PipelineConfig
from mg_factor.datasets.synthetic import make_tabletop_scene
from mg_factor.demo import DemoConfig, run_demo
from mg_factor.evaluation.grasp_ap import (GraspBenchConfig, cloud_grasps, clouds_grasp_ap, grasp_surface,
                                           gt_depth_cloud, gt_depth_maps)
from mg_factor.evaluation.grasp_quality import SceneGraspEvaluator
from mg_factor.fuse import FusedCloud
from mg_factor.io.atomic import write_json

CELL_RUNS = {"triangulation": ("AB", "A"), "pose_alignment": ("B", "none")}


def colmap_cloud(scene) -> FusedCloud | None:
    """COLMAP sparse (known poses) as a FusedCloud: each point's first observation gives view and pixel."""
    from mg_factor.evaluation.colmap_baseline import run_colmap_sparse

    try:
        b = run_colmap_sparse(scene)
    except Exception as e:  # no points / pycolmap failure: reported as missing
        print(f"colmap sparse failed: {e}")
        return None
    first = np.unique(b.obs_point, return_index=True)[1]
    view = b.obs_view[first]
    H, W = scene.hw
    pix = np.clip(np.rint(b.obs_uv[first]), 0, [W - 1, H - 1]).astype(np.int32)
    n = len(b.points)
    return FusedCloud(b.points, b.colors, np.zeros(n), view, pix, tuple(v.name for v in scene.views))


def demo_config(family: str, seed: int, n_views: int, pipeline: PipelineConfig = PipelineConfig()) -> DemoConfig:
    """The presets 'smooth' / 'pixel_noise' as such, any other name as a simulator error family."""
    if family in ("smooth", "pixel_noise"):
        return DemoConfig(seed=seed, n_views=n_views, preset=family, pipeline=pipeline)
    return DemoConfig(seed=seed, n_views=n_views, family=family, pipeline=pipeline)


def scene_cells(family: str, seed: int, n_views: int, config: GraspBenchConfig, colmap: bool,
                gt_only: bool = False) -> dict:
    syn = make_tabletop_scene(seed, replace(DemoConfig().scene, n_views=n_views))
    ev = SceneGraspEvaluator(syn.object_meshes, config.evaluation)
    out = {"family": family, "seed": seed, "n_views": n_views, "cells": {}}
    gt = clouds_grasp_ap({"gt": gt_depth_cloud(syn.scene)}, syn.scene, None, ("plain",), config, ev,
                         {"gt": gt_depth_maps(syn.scene)})
    out["cells"]["gt"] = gt["gt"]
    for source, (refined_name, unrefined_name) in ({} if gt_only else CELL_RUNS).items():
        t = time.perf_counter()
        res = run_demo(demo_config(family, seed, n_views, replace(PipelineConfig(), scale_source=source)))
        out.setdefault("pipeline_s", {})[source] = time.perf_counter() - t
        r = clouds_grasp_ap({refined_name: res.cloud}, syn.scene, None, ("plain", "filtered", "ranked"), config, ev,
                            {refined_name: res.depth_refined})
        r.update(clouds_grasp_ap({unrefined_name: res.cloud_unrefined}, syn.scene, None, ("plain",), config, ev,
                                 {unrefined_name: res.depth_scaled}))
        out["cells"].update(r)
        if source == "triangulation":
            out["_ab_cloud"], out["_ab_depth"] = res.cloud, res.depth_refined
    if colmap and not gt_only:
        c = colmap_cloud(syn.scene)
        out["cells"]["colmap_sparse"] = (clouds_grasp_ap({"c": c}, syn.scene, None, ("plain",), config, ev)["c"]
                                         if c is not None else None)
    out["_syn"] = syn
    return out


def _val(cell, how="plain", key="ap"):
    if cell is None or cell.get(how) is None:
        return np.nan
    return cell[how][key]


def summarise(scenes: list) -> dict:
    fams = sorted({s["family"] for s in scenes if s["n_views"] == 5})
    table = {}
    for f in fams:
        rows = [s for s in scenes if s["family"] == f and s["n_views"] == 5]
        names = sorted({c for s in rows for c in s["cells"]})
        t = {}
        for c in names:
            for how in ("plain", "filtered", "ranked"):
                for key in ("ap", "precision_at_10"):
                    v = [_val(s["cells"].get(c), how, key) for s in rows]
                    if np.all(np.isnan(v)):
                        continue
                    t[f"{c}/{how}/{key}"] = float(np.nanmean(v))
        t["n_scenes"] = len(rows)
        table[f] = t
    return table


def write_markdown(path: Path, summary: dict, sweep: dict) -> None:
    L = ["# Grasp AP on synthetic scenes (GraspNet-1Billion procedure, exact meshes)", "",
         "AP and precision@10 in percent, mean over seeds; 5 views.", ""]
    cells = ("gt", "none", "A", "B", "AB", "colmap_sparse")
    for f, t in summary.items():
        L += [f"## {f} ({t['n_scenes']} scenes)", "", "| cloud | AP | P@10 |", "|---|---|---|"]
        for c in cells:
            if f"{c}/plain/ap" in t:
                L.append(f"| {c} | {t[f'{c}/plain/ap']:.1f} | {t[f'{c}/plain/precision_at_10']:.1f} |")
        for how, label in (("filtered", "AB, default filter"), ("ranked", "AB, ranked by sigma-weighted support")):
            if f"AB/{how}/ap" in t:
                L.append(f"| {label} | {t[f'AB/{how}/ap']:.1f} | {t[f'AB/{how}/precision_at_10']:.1f} |")
        if "gt/plain/ap" in t and "AB/plain/ap" in t:
            L += ["", f"AB / GT AP = {t['AB/plain/ap'] / max(t['gt/plain/ap'], 1e-9):.3f}"]
        L.append("")
    if sweep:
        L += ["## View-count sweep (AP)", "", "| views | GT | AB |", "|---|---|---|"]
        for n in sorted(sweep, key=int):
            L.append(f"| {n} | {sweep[n]['gt']:.1f} | {sweep[n]['AB']:.1f} |")
    path.write_text("\n".join(L) + "\n")


def plot_sweep(path: Path, sweep: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = sorted(sweep, key=int)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for key, lab in (("gt", "ground-truth depth cloud"), ("AB", "ours (A+B)")):
        ax.plot([int(x) for x in n], [sweep[x][key] for x in n], "o-", label=lab)
    ax.set_xlabel("views")
    ax.set_ylabel("grasp AP (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_kept_rejected(path: Path, cloud: FusedCloud, scene, config: GraspBenchConfig, depth=None) -> None:
    """Top view of the AB cloud (coloured by sigma) with its 40 best grasps, each drawn as its jaw line and
    approach tick: solid and coloured by the ranking's support factor 1 - exp(-n_eff / n_ref)
    (``mg_factor.grasping.selection``; green = supported, red = ranked down), dashed black when the default
    filter rejects it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mg_factor.grasping.selection import effective_support
    from mg_factor.grasps import filter_grasps

    cloud = grasp_surface(cloud, scene, depth, config)
    g = cloud_grasps(cloud, scene, config, depth).grasps[:40]
    fig, ax = plt.subplots(figsize=(6, 5))
    sc = ax.scatter(cloud.points[:, 0], cloud.points[:, 1], c=cloud.sigma * 1000, s=0.3, cmap="viridis",
                    vmin=0, vmax=max(1e-6, np.percentile(cloud.sigma * 1000, 95)))
    fig.colorbar(sc, ax=ax, label="sigma (mm)")
    if len(g):
        keep = filter_grasps(g, cloud, config.filter).keep
        factor = 1 - np.exp(-effective_support(g, cloud, config.ranking) / config.ranking.support_ref_points)
        cmap = plt.get_cmap("RdYlGn")
        R = g[:, 4:13].reshape(-1, 3, 3)
        c = g[:, 13:16] + g[:, 3:4] * R[:, :, 0]
        for k in range(len(g)):
            col, ls = (cmap(float(factor[k])), "-") if keep[k] else ("k", "--")
            a, b = c[k] - g[k, 1] / 2 * R[k, :, 1], c[k] + g[k, 1] / 2 * R[k, :, 1]
            ax.plot([a[0], b[0]], [a[1], b[1]], color=col, lw=1.2, ls=ls)
            tail = c[k] - 0.02 * R[k, :, 0]
            ax.plot([c[k, 0], tail[0]], [c[k, 1], tail[1]], color=col, lw=0.6, ls=ls)
        ax.set_title(f"top {len(g)} grasps by score: support factor (red 0 - green 1); "
                     f"{int((~keep).sum())} filtered (dashed)", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--families", nargs="*", default=["smooth", "pixel_noise"])
    ap.add_argument("--sweep-views", type=int, nargs="*", default=[2, 3, 4, 5, 6, 7, 8, 9])
    ap.add_argument("--sweep-seeds", type=int, nargs="*", default=[0])
    ap.add_argument("--no-colmap", action="store_true")
    ap.add_argument("--detector", default="antipodal", choices=["antipodal", "contact-graspnet"])
    ap.add_argument("--gt-only", action="store_true", help="only the ground-truth depth cloud (no pipeline runs)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    config = GraspBenchConfig(detector=a.detector)
    scenes, sweep_rows, figure_done = [], [], False

    def dump():
        summary = summarise(scenes)
        sweep = {}
        for n in sorted({r["n_views"] for r in sweep_rows}):
            rows = [r for r in sweep_rows if r["n_views"] == n]
            sweep[str(n)] = {k: float(np.nanmean([r[k] for r in rows])) for k in ("gt", "AB")}
        clean = [{k: v for k, v in s.items() if not k.startswith("_")} for s in scenes]
        write_json(out / "grasp_ap.json", {"summary": summary, "sweep": sweep, "scenes": clean,
                                           "sweep_rows": sweep_rows})
        write_markdown(out / "grasp_ap.md", summary, sweep)
        if len(sweep) >= 2:
            plot_sweep(out / "grasp_ap_vs_views.png", sweep)
        return summary, sweep

    for fam in a.families:
        for seed in a.seeds:
            t = time.perf_counter()
            s = scene_cells(fam, seed, 5, config, not a.no_colmap, a.gt_only)
            if not figure_done and not a.gt_only:
                plot_kept_rejected(out / "grasps_kept_rejected.png", s["_ab_cloud"], s["_syn"].scene, config,
                                   s["_ab_depth"])
                figure_done = True
            s.pop("_ab_cloud", None), s.pop("_ab_depth", None), s.pop("_syn")
            scenes.append(s)
            print(f"{fam} seed {seed}: " + ", ".join(f"{c} {_val(v):.1f}" for c, v in s["cells"].items())
                  + f"  ({time.perf_counter() - t:.0f}s)", flush=True)
            dump()
    for n in a.sweep_views:
        for seed in a.sweep_seeds:
            syn = make_tabletop_scene(seed, replace(DemoConfig().scene, n_views=n))
            ev = SceneGraspEvaluator(syn.object_meshes, config.evaluation)
            res = run_demo(demo_config("smooth", seed, n))
            r = clouds_grasp_ap({"gt": gt_depth_cloud(syn.scene), "AB": res.cloud}, syn.scene, None, ("plain",),
                                config, ev, {"gt": gt_depth_maps(syn.scene), "AB": res.depth_refined})
            sweep_rows.append({"n_views": n, "seed": seed, "gt": r["gt"]["plain"]["ap"], "AB": r["AB"]["plain"]["ap"]})
            print(f"sweep {n} views seed {seed}: gt {sweep_rows[-1]['gt']:.1f} AB {sweep_rows[-1]['AB']:.1f}", flush=True)
            dump()
    summary, sweep = dump()
    print(json.dumps(summary, indent=1))
    return {"summary": summary, "sweep": sweep}


if __name__ == "__main__":
    main()
