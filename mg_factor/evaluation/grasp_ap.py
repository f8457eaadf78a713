"""Grasp AP of clouds on synthetic scenes (exact meshes): ground-truth depth cloud vs ours, selections.

``clouds_grasp_ap`` generates antipodal grasps on each cloud (``mg_factor.grasping``), optionally filters
or ranks them by sigma, and scores them with ``SceneGraspEvaluator`` (GraspNet-1Billion's procedure on the
scene's object meshes). The synthetic world is the table frame, so the support plane is z = 0 for every
cloud alike; object ids come from the scene's instance labels through each point's view and pixel.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Mapping, Optional

import numpy as np

from mg_factor.evaluation.grasp_quality import GraspEvalConfig, SceneGraspEvaluator
from mg_factor.fuse import FuseConfig, FusedCloud, merge_duplicates, segmentation_masks, unproject_views
from mg_factor.grasping.antipodal import AntipodalConfig
from mg_factor.grasping.contact_graspnet import ContactGraspNetConfig, unavailable_reason
from mg_factor.grasping.scene import (antipodal_obstacles, antipodal_surface, background_points, depth_obstacles,
                                      grasps_for_views)
from mg_factor.grasping.selection import SigmaRankConfig, filter_by_sigma, rank_by_sigma
from mg_factor.grasps import GraspFilterConfig
from mg_factor.types import DepthMaps, Scene

SELECTIONS = ("plain", "filtered", "ranked")
"""How grasps are selected before evaluation: as generated, filtered (``filter_grasps`` defaults), ranked by
sigma-weighted support (``rank_by_sigma``)."""
TABLE_PLANE = np.array([0.0, 0.0, 1.0, 0.0])


@dataclass(frozen=True)
class GraspBenchConfig:
    """Grasp AP settings."""

    generator: AntipodalConfig = field(default_factory=AntipodalConfig)
    """Antipodal generator."""
    surface: str = "dense"
    """What the antipodal generator sees: 'dense' (default: the fused cloud plus every object pixel of the
    dense depth maps it was fused from, ``mg_factor.grasping.scene.dense_surface``) or 'fused' (the fused
    cloud alone, the paper's matched pixels); either less the points another view sees through
    (``AntipodalConfig.free_space_tol_m``). Contact-GraspNet always gets the fused cloud as it is."""
    detector: str = "antipodal"
    """Grasp detector: 'antipodal' (``generator``) or 'contact-graspnet' (``contact_graspnet``, extra 'cgn')."""
    contact_graspnet: ContactGraspNetConfig = field(default_factory=ContactGraspNetConfig)
    """Contact-GraspNet detector."""
    evaluation: GraspEvalConfig = field(default_factory=GraspEvalConfig)
    """GraspNet evaluation."""
    filter: GraspFilterConfig = field(default_factory=GraspFilterConfig)
    """Sigma filter (``mg_factor.grasps``)."""
    ranking: SigmaRankConfig = field(default_factory=SigmaRankConfig)
    """Sigma ranking (``mg_factor.grasping.selection``)."""


def gt_depth_maps(scene: Scene) -> DepthMaps:
    """The views' reference (exact, on synthetic scenes) depth as DepthMaps."""
    return DepthMaps(tuple(v.depth for v in scene.views), tuple(np.ones(v.hw, np.float32) for v in scene.views))


def gt_depth_cloud(scene: Scene, fuse: FuseConfig = FuseConfig()) -> FusedCloud:
    """The cloud of the views' exact depth under the same segmentation, merged on the fusion voxel
    (no correspondence mask, no radius filter): the upper bound on geometry the detector can get."""
    S = segmentation_masks(scene, fuse)
    cloud = unproject_views(scene, gt_depth_maps(scene), [S[k] & (v.depth > fuse.min_depth_m) for k, v in enumerate(scene.views)])
    return merge_duplicates(cloud, fuse.merge_voxel_m)


def grasp_surface(cloud: FusedCloud, scene: Scene, depth: Optional[DepthMaps],
                  config: GraspBenchConfig = GraspBenchConfig()) -> FusedCloud:
    """The cloud the detector works on (see ``GraspBenchConfig.surface``; the antipodal detector also drops
    points that another view sees through, ``mg_factor.grasping.scene.antipodal_surface``); sigma selections
    use it too."""
    if config.surface not in ("dense", "fused"):
        raise ValueError(f"unknown grasp surface {config.surface!r}, choose 'dense' or 'fused'")
    if depth is None or config.detector != "antipodal":
        return cloud
    surf, _ = antipodal_surface(cloud, depth.depth, [v.K for v in scene.views], [v.T_world_cam for v in scene.views],
                                [v.instance_ids for v in scene.views], TABLE_PLANE, config.generator,
                                config.surface == "dense", depth.sigma, depth.conf)
    return surf


def cloud_grasps(cloud: FusedCloud, scene: Scene, config: GraspBenchConfig = GraspBenchConfig(),
                 depth: Optional[DepthMaps] = None):
    """``GraspSet`` on a cloud of ``scene`` (ids from its instance maps, table plane z = 0); ``depth``: the
    dense depth maps the cloud was fused from, whose pixels are collision obstacles too (as
    ``mg-factor grasps`` does with depth/<view>.npz)."""
    Ts = [v.T_world_cam for v in scene.views]
    Ks = [v.K for v in scene.views]
    inst = [v.instance_ids for v in scene.views]
    if config.detector == "contact-graspnet":
        from mg_factor.grasping.contact_graspnet import detect_for_views

        obs = depth_obstacles(depth.depth, Ks, Ts, inst, cloud.points, TABLE_PLANE) if depth is not None else None
        # the network's table: background pixels of the same depth maps (none without them)
        bg = (background_points(depth.depth, Ks, Ts, [np.asarray(m) == 0 for m in inst])
              if depth is not None else None)
        return detect_for_views(cloud.points, cloud.view, cloud.pixel, Ts, inst, TABLE_PLANE, bg, obs,
                                config.contact_graspnet)
    if config.detector != "antipodal":
        raise ValueError(f"unknown detector {config.detector!r}")
    obs = (antipodal_obstacles(depth.depth, Ks, Ts, inst, cloud.points, TABLE_PLANE, config.generator)
           if depth is not None else None)
    return grasps_for_views(cloud.points, cloud.view, cloud.pixel, Ts, inst, TABLE_PLANE, config.generator, obs)


def select(grasps: np.ndarray, cloud: FusedCloud, how: str, config: GraspBenchConfig) -> np.ndarray:
    if how == "plain":
        return grasps
    if how == "filtered":
        return filter_by_sigma(grasps, cloud, config.filter)
    if how == "ranked":
        return rank_by_sigma(grasps, cloud, config.ranking)
    raise ValueError(f"unknown selection {how!r}, choose from {SELECTIONS}")


def clouds_grasp_ap(clouds: Mapping[str, FusedCloud], scene: Scene, object_meshes,
                    selections=SELECTIONS, config: GraspBenchConfig = GraspBenchConfig(),
                    evaluator: Optional[SceneGraspEvaluator] = None,
                    depths: Optional[Mapping[str, DepthMaps]] = None) -> dict:
    """AP / precision@10 (percent) of every cloud x selection: {cloud: {selection: {...}}}.

    ``clouds`` maps names (e.g. 'gt', 'refined', 'unrefined') to FusedClouds of ``scene``; selections
    other than 'plain' need sigma (clouds without any known sigma report them as None). ``depths``: per
    cloud name, the dense depth maps it was fused from (collision obstacles, see ``cloud_grasps``)."""
    ev = evaluator or SceneGraspEvaluator(object_meshes, config.evaluation)
    out: dict = {}
    for name, cloud in clouds.items():
        t0 = time.perf_counter()
        depth = (depths or {}).get(name)
        cloud = grasp_surface(cloud, scene, depth, config)
        gs = cloud_grasps(cloud, scene, config, depth)
        t_gen = time.perf_counter() - t0
        cell = {}
        for how in selections:
            if how != "plain" and not np.any(cloud.sigma > 0):
                cell[how] = None
                continue
            t1 = time.perf_counter()
            g = select(gs.grasps, cloud, how, config)
            r = ev.evaluate(g)
            cell[how] = {"ap": r["ap"], "precision_at_10": r["precision_at_10"], "n_grasps": int(len(g)),
                         "n_evaluated": int(len(r["scores"])), "n_success_1.2": int(np.sum(r["scores"] > 0)),
                         "n_collision": int(r["collision"].sum()), "seconds_eval": time.perf_counter() - t1}
        cell["seconds_generation"] = t_gen
        cell["messages"] = list(gs.messages)
        out[name] = cell
    return out


GRASP_KEYS = ("grasp_ap", "grasp_p10", "grasp_ap_filtered", "grasp_p10_filtered", "grasp_ap_ranked",
              "grasp_p10_ranked", "grasp_ap_cgn", "grasp_p10_cgn")
"""Flat per-cell keys ``cell_grasp_metrics`` adds to ``mg-factor evaluate``'s ablation cells (percent); the
``_cgn`` ones are Contact-GraspNet's (plain selection), present when the extra 'cgn' is installed."""


def cell_grasp_metrics(scene: Scene, object_meshes, cloud: Optional[FusedCloud], depth: Optional[DepthMaps] = None,
                       config: GraspBenchConfig = GraspBenchConfig()) -> dict:
    """Grasp AP / precision@10 of one cloud as flat ``GRASP_KEYS`` (sigma selections only when the cloud has
    sigma); {} without a cloud."""
    if cloud is None:
        return {}
    r = clouds_grasp_ap({"c": cloud}, scene, object_meshes, SELECTIONS, config, depths={"c": depth})["c"]
    out = {}
    for how, suffix in (("plain", ""), ("filtered", "_filtered"), ("ranked", "_ranked")):
        if r.get(how) is not None:
            out["grasp_ap" + suffix] = r[how]["ap"]
            out["grasp_p10" + suffix] = r[how]["precision_at_10"]
    if config.detector == "antipodal" and unavailable_reason() is None:
        # both detectors where both are present
        rc = clouds_grasp_ap({"c": cloud}, scene, object_meshes, ("plain",), replace(config, detector="contact-graspnet"),
                             depths={"c": depth})["c"]["plain"]
        out["grasp_ap_cgn"], out["grasp_p10_cgn"] = rc["ap"], rc["precision_at_10"]
    return out


def gt_grasp_metrics(scene: Scene, object_meshes, config: GraspBenchConfig = GraspBenchConfig()) -> dict:
    """``cell_grasp_metrics`` of the ground-truth depth cloud (the upper bound)."""
    return cell_grasp_metrics(scene, object_meshes, gt_depth_cloud(scene, FuseConfig()), gt_depth_maps(scene), config)


def grasp_table_md(ablation: dict, gt: Optional[dict]) -> list:
    """Markdown lines: grasp AP / precision@10 per ablation cell (and sigma selections of AB) vs the GT cloud."""
    def f(x):
        return "n/a" if x is None or not np.isfinite(x) else f"{x:.1f}"
    cgn = any("grasp_ap_cgn" in (m or {}) for m in [gt, *ablation.values()])

    def more(m):       # Contact-GraspNet's columns, when it ran
        return f" {f(m.get('grasp_ap_cgn'))} | {f(m.get('grasp_p10_cgn'))} |" if cgn else ""
    L = ["", "## Grasp AP (GraspNet-1Billion procedure on the exact meshes, percent; docs/grasps.md)", "",
         "| cloud | AP | P@10 |" + (" Contact-GraspNet AP | Contact-GraspNet P@10 |" if cgn else ""),
         "|---|---|---|" + ("---|---|" if cgn else "")]
    if gt:
        L.append(f"| ground-truth depth | {f(gt.get('grasp_ap'))} | {f(gt.get('grasp_p10'))} |" + more(gt))
    for c in ("none", "A", "B", "AB"):
        m = ablation.get(c, {})
        L.append(f"| {c} | {f(m.get('grasp_ap'))} | {f(m.get('grasp_p10'))} |" + more(m))
    ab = ablation.get("AB", {})
    for how, label in (("filtered", "default filter"), ("ranked", "ranked by sigma-weighted support")):
        if f"grasp_ap_{how}" in ab:
            L.append(f"| AB, {label} | {f(ab[f'grasp_ap_{how}'])} | {f(ab[f'grasp_p10_{how}'])} |"
                     + (" | |" if cgn else ""))
    return L + [""]
