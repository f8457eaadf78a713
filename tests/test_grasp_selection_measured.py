"""Measured effect of uncertainty-aware grasp selection on grasp AP (the README's Grasps figures).

Synthetic scenes with exact meshes, 5 views, the AB cloud (triangulated scale + refinement) of
``mg-factor demo``; grasps from the antipodal generator, scored by GraspNet-1Billion's procedure
(``SceneGraspEvaluator``). Three families x two seeds (smooth, flat_descriptors, heavy_tail; seeds 0-1): the
full table over eight families and seeds 0-4 comes from ``bench/measure_grasps.py`` (docs/grasps.md).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

FAMILIES = ("smooth", "flat_descriptors", "heavy_tail")
SEEDS = (0, 1)


def _demo_config(family: str, seed: int):
    from mg_factor.demo import DemoConfig

    if family in ("smooth", "pixel_noise"):
        return DemoConfig(seed=seed, n_views=5, preset=family)
    return DemoConfig(seed=seed, n_views=5, family=family)


@pytest.fixture(scope="module")
def measured():
    from mg_factor.datasets.synthetic import make_tabletop_scene
    from mg_factor.demo import DemoConfig, run_demo
    from mg_factor.evaluation.grasp_ap import GraspBenchConfig, clouds_grasp_ap, gt_depth_cloud, gt_depth_maps
    from mg_factor.evaluation.grasp_quality import SceneGraspEvaluator

    config = GraspBenchConfig()
    out = {}
    for fam in FAMILIES:
        rows = []
        for seed in SEEDS:
            syn = make_tabletop_scene(seed, replace(DemoConfig().scene, n_views=5))
            ev = SceneGraspEvaluator(syn.object_meshes, config.evaluation)
            res = run_demo(_demo_config(fam, seed))
            r = clouds_grasp_ap({"AB": res.cloud}, syn.scene, None, ("plain", "filtered", "ranked"), config, ev,
                                {"AB": res.depth_refined})["AB"]
            gt = clouds_grasp_ap({"gt": gt_depth_cloud(syn.scene)}, syn.scene, None, ("plain",), config, ev,
                                 {"gt": gt_depth_maps(syn.scene)})["gt"]["plain"]
            rows.append({how: (r[how]["ap"], r[how]["precision_at_10"]) for how in ("plain", "filtered", "ranked")}
                        | {"gt": (gt["ap"], gt["precision_at_10"])})
        out[fam] = {k: np.mean([row[k] for row in rows], axis=0) for k in rows[0]}
    print({f: {k: np.round(v, 1).tolist() for k, v in m.items()} for f, m in out.items()})
    return out


@pytest.mark.slow
def test_support_ranking_raises_precision_and_never_lowers_ap(measured):
    """The default ranking (sigma-weighted support times the contact angle measured on the cloud,
    ``SigmaRankConfig``), on the dense grasp surface with the free-space test: AP +6.1 (smooth), +3.3
    (flat_descriptors), +4.2 (heavy_tail); precision@10 +9.2, +5.0 and +6.7. The figures are pinned within
    2 AP points and 5 precision points (one grasp of a top ten): changes of the estimate within the LM's
    convergence tolerance (the data-only pass's chord steps: 99.9 % of the depth variables moved by less than
    1 um, a few reverted ones by millimetres) moved them by up to 1.8 and 5."""
    # the README's figures (AP, precision@10)
    tol = np.array([2.0, 5.0 + 1e-9])
    np.testing.assert_array_less(np.abs(measured["smooth"]["plain"] - [88.8, 90.0]), tol)
    np.testing.assert_array_less(np.abs(measured["smooth"]["ranked"] - [94.9, 99.2]), tol)
    np.testing.assert_array_less(np.abs(measured["flat_descriptors"]["plain"] - [92.1, 95.0]), tol)
    np.testing.assert_array_less(np.abs(measured["flat_descriptors"]["ranked"] - [95.4, 100.0]), tol)
    np.testing.assert_array_less(np.abs(measured["heavy_tail"]["plain"] - [89.0, 93.3]), tol)
    np.testing.assert_array_less(np.abs(measured["heavy_tail"]["ranked"] - [93.2, 100.0]), tol)
    d = {f: measured[f]["ranked"] - measured[f]["plain"] for f in FAMILIES}
    assert min(x[0] for x in d.values()) >= -1.0            # issue 12: never lowers AP by more than 1 point
    assert max(x[1] for x in d.values()) >= 5.0 - 1e-9      # issue 12: precision@10 +5 on at least one family
    assert min(x[1] for x in d.values()) >= 0.0


@pytest.mark.slow
def test_default_filter_does_not_lower_ap(measured):
    """The default filter (20 points in the closing region, contact sigma <= 0.1 m) changes AP by less than
    1 point (measured 0.0 on all three: on the dense grasp surface it rejects none of these grasps); the
    former 5 mm contact bound lowered it (docs/grasps.md)."""
    for f in FAMILIES:
        assert abs(measured[f]["filtered"][0] - measured[f]["plain"][0]) < 1.0


@pytest.mark.slow
def test_ab_cloud_ap_against_ground_truth_cloud(measured):
    """AB / ground-truth-cloud AP, measured 0.91 (smooth), 0.94 (flat_descriptors) and 0.91 (heavy_tail) with
    the free-space test and the coupled estimator of issue 11 (0.95, 0.94, 0.85 before it; smooth and
    flat_descriptors 0.94 and 0.87 before the free-space test, 0.88 and 0.78 on the fused cloud alone)."""
    ratio = {f: measured[f]["plain"][0] / measured[f]["gt"][0] for f in FAMILIES}
    assert ratio["smooth"] == pytest.approx(0.91, abs=0.03)
    assert ratio["flat_descriptors"] == pytest.approx(0.94, abs=0.03)
    assert ratio["heavy_tail"] == pytest.approx(0.91, abs=0.03)
