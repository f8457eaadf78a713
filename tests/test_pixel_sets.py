"""The named pixel sets of report.json (matched / fused / fused_propagated / gt_covered) against direct counts
and exact depth, and ``mg-factor evaluate`` per simulator family."""
from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mg_factor.datasets.synthetic import SyntheticSceneConfig
from mg_factor.demo import DemoConfig, run_demo
from mg_factor.evaluation.metrics import pixel_set_metrics, pixel_sets
from mg_factor.geometry import look_at
from mg_factor.progress import Progress
from mg_factor.types import DepthMaps, Scene, View


def _tiny_scene():
    """Two cameras 0.5 m above the table (z = 0) looking down: an object (label 1, top 5 cm above the table),
    table (label 0 at z = 0) and a floor patch (label 0, 20 cm below the table: not table)."""
    H, W = 12, 16
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])
    depth = np.full((H, W), 0.5, np.float32)
    labels = np.zeros((H, W), np.int32)
    depth[2:6, 3:9], labels[2:6, 3:9] = 0.45, 1
    depth[8:, 12:] = 0.7
    depth[0, 0] = 0.0  # no reference
    views = tuple(View(f"{k:04d}", np.zeros((H, W, 3), np.uint8), K,
                       look_at((0.03 * k, 0.0, 0.5), (0.03 * k, 0.0, 0.0), up=(0.0, 1.0, 0.0)),
                       depth=depth, instance_ids=labels, depth_is_exact=True) for k in range(2))
    return Scene("tiny", views, "test")


def test_pixel_set_metrics_equal_direct_counts_on_a_tiny_scene():
    scene = _tiny_scene()
    rng = np.random.default_rng(0)
    v = scene.views[0]
    est, matched, fused = [], [], []
    for _ in scene.views:
        e = np.where(v.depth > 0, v.depth + rng.normal(0, 0.004, v.hw), 0.0).astype(np.float32)
        e[1, 1] = 0.0  # a pixel without estimate
        mk = rng.random(v.hw) < 0.3
        est.append(e), matched.append(mk), fused.append((rng.random(v.hw) < 0.6) | (mk & (v.instance_ids > 0)))
    seg = [w.instance_ids > 0 for w in scene.views]
    sets = pixel_sets(scene, matched, fused, seg)
    m = pixel_set_metrics(scene, DepthMaps(tuple(est), tuple(np.ones(v.hw, np.float32) for _ in est)), sets)

    ok = np.stack([(e > 0) & (v.depth > 0) for e in est])
    err = np.stack([np.abs(e - v.depth) for e in est])
    matched, fused, seg, est = np.stack(matched), np.stack(fused), np.stack(seg), np.stack(est)
    assert m["matched"]["n_pixels"] == int((matched & ok).sum())
    assert m["matched"]["median_abs_mm"] == pytest.approx(np.median(err[matched & ok]) * 1000, rel=1e-6)
    prop = fused & ~matched
    assert m["fused"]["n_pixels"] == int((fused & ok).sum())
    assert m["fused_propagated"]["n_pixels"] == int((prop & ok).sum())
    assert m["fused"]["share_propagated"] == pytest.approx((prop & ok).sum() / (fused & ok).sum())
    assert m["fused"]["acc_1cm"] == pytest.approx(np.mean(err[fused & ok] < 0.01))
    # Ground truth: reference depth on the object or on the table (z = 0); the floor patch is neither.
    table = np.stack([(v.instance_ids == 0) & (v.depth == np.float32(0.5))] * 2)
    gt = (np.stack([v.depth] * 2) > 0) & (seg | table)
    assert not gt[:, 8:, 12:].any() and gt[:, 2:6, 3:9].all()
    cov = gt & fused & (est > 0)
    g = m["gt_covered"]
    assert g["n_gt_pixels"] == int(gt.sum()) and g["n_pixels"] == int(cov.sum())
    assert 0 <= g["share"] <= 1 and g["share"] == pytest.approx(cov.sum() / gt.sum())
    assert g["share_within_5mm"] == pytest.approx((cov & (err < 0.005)).sum() / gt.sum())
    assert g["segmented_share"] == pytest.approx((cov & seg).sum() / (gt & seg).sum())
    assert g["table_share"] == pytest.approx((cov & table).sum() / table.sum())


@pytest.fixture(scope="module")
def demo_result():
    cfg = DemoConfig(seed=1, n_views=3, scene=SyntheticSceneConfig(width=256, height=144))
    return run_demo(cfg, Progress(quiet=True))


def test_pipeline_sets_are_the_variables_v_i_and_their_difference(demo_result):
    res = demo_result
    V = res.refine_result.graph.vars
    rep = res.report
    # matched = the pixels of the depth variables, one per variable.
    assert rep["pixel_sets"]["n_matched"] == V.n_vars == rep["refinement"]["n_variables"]
    for k, mk in enumerate(res.matched_masks):
        pix = np.sort(V.pix_of_var[V.view_of_var == k])
        assert np.array_equal(np.flatnonzero(mk.reshape(-1)), pix)
    # fused = V_i of the cloud; fused_propagated = V_i minus the variables.
    for k in range(len(res.scene)):
        assert np.array_equal(res.pixel_sets.fused[k], res.fusion_masks[k])
        assert np.array_equal(res.pixel_sets.propagated[k], res.fusion_masks[k] & ~res.matched_masks[k])
    for stage in ("scaled", "stage1", "refined"):
        m = rep["metrics"][stage]
        # Exact depth everywhere, every estimate > 0 on these pixels: counts are the masks' sizes.
        assert m["matched"]["n_pixels"] == V.n_vars
        assert m["fused"]["n_pixels"] == rep["pixel_sets"]["n_fused"]
        assert m["fused_propagated"]["n_pixels"] == rep["pixel_sets"]["n_fused_propagated"]
        assert m["fused"]["share_propagated"] == pytest.approx(
            rep["pixel_sets"]["n_fused_propagated"] / rep["pixel_sets"]["n_fused"])
        assert 0 <= m["gt_covered"]["share"] <= 1
    # The refined matched-set error is the error of the variables' own depth against the exact depth.
    z = np.concatenate([res.depth_refined.depth[k].reshape(-1)[V.pix_of_var[V.view_of_var == k]]
                        for k in range(len(res.scene))])
    zt = np.concatenate([res.scene.views[k].depth.reshape(-1)[V.pix_of_var[V.view_of_var == k]]
                         for k in range(len(res.scene))])
    assert rep["metrics"]["refined"]["matched"]["median_abs_mm"] == pytest.approx(
        np.median(np.abs(z.astype(np.float64) - zt)) * 1000, rel=1e-6)
    # Most of the cloud's pixels hold no variable (the 83 %): the sets must say so.
    assert rep["metrics"]["refined"]["fused"]["share_propagated"] > 0.5


def test_depth_errors_png_uses_the_report_sets(demo_result, tmp_path):
    from mg_factor.evaluation.plots import plot_depth_errors
    p = plot_depth_errors(demo_result.scene, demo_result.depth_stages(), demo_result.pixel_sets,
                          tmp_path / "depth_errors.png")
    assert p is not None and p.stat().st_size > 5000


def test_evaluation_modules_do_not_import_the_pipeline_or_the_apps():
    root = Path(__import__("mg_factor.evaluation", fromlist=["x"]).__file__).parent
    for path in root.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            for n in names:
                assert not n.startswith(("mg_factor.pipeline", "mg_factor.apps", "mg_factor.demo")), (path.name, n)


def test_evaluate_reports_every_family_on_every_pixel_set(tmp_path):
    from mg_factor.apps.evaluate import CELLS, PIXEL_SET_KEYS, EvaluateConfig, run_evaluation

    cfg = EvaluateConfig(seeds=(0,), n_views=3, width=256, height=144, sweep_views=(), colmap=False,
                         figures=False, families=("smooth", "heavy_tail"))
    s = run_evaluation(tmp_path, cfg, Progress(quiet=True))
    js = json.loads((tmp_path / "summary.json").read_text())
    assert list(js["families"]) == ["smooth", "heavy_tail"]
    assert js["ablation"] == js["families"]["smooth"]["ablation"]
    for fam in ("smooth", "heavy_tail"):
        for cell in CELLS:
            row = js["families"][fam]["ablation"][cell]
            for k in PIXEL_SET_KEYS:
                if k != "gt_covered_table_share" or k in row:
                    assert isinstance(row[k], (int, float)) and math.isfinite(row[k]), (fam, cell, k)
            assert 0 < row["fused_share_propagated"] < 1 and 0 < row["gt_covered_share"] < 1
    # The heavy-tailed front end really is another front end: its unrefined depth error differs.
    assert s["families"]["heavy_tail"]["ablation"]["A"]["matched_median_abs_mm"] != \
        s["families"]["smooth"]["ablation"]["A"]["matched_median_abs_mm"]
    md = (tmp_path / "report.md").read_text()
    assert "## Simulator families" in md and "### heavy_tail" in md and "depth error on the pixel sets" in md
    rows = (tmp_path / "families.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * len(CELLS)
