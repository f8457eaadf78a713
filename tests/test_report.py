"""``mg-factor evaluate`` / ``compare-colmap`` on tiny synthetic scenes: files, numbers, and measured claims."""
from __future__ import annotations

import csv
import json
import math

import pytest

from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.errors import InputError
from mg_factor.apps import compare as cmp
from mg_factor.apps import evaluate as rp
from mg_factor.io import colmap as cio
from mg_factor.progress import Progress

TINY = rp.EvaluateConfig(seeds=(0,), n_views=3, width=256, height=144, sweep_views=(2, 3))


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    return out, rp.run_evaluation(out, TINY, Progress(quiet=True))


def test_report_folder_has_every_artefact(evaluated):
    out, _ = evaluated
    for name in ("report.md", "summary.json", "ablation.csv", "view_sweep.csv", "runtime.csv", "per_scene.csv",
                 "ablation.png", "view_sweep.png", "runtime.png", "ours_vs_colmap.png", "depth_errors.png",
                 "consistency.png", "clouds_top_view.png"):
        assert (out / name).exists(), name
    md = (out / "report.md").read_text()
    for heading in ("## Ablation", "## Ours vs COLMAP", "## View-count sweep", "## Runtime breakdown", "## Checks"):
        assert heading in md
    rows = list(csv.DictReader((out / "ablation.csv").open()))
    assert [r["cell"] for r in rows] == list(rp.CELLS)


def test_summary_json_schema_and_values(evaluated):
    out, summary = evaluated
    js = json.loads((out / "summary.json").read_text())  # strict JSON (no NaN / inf)
    for cell in rp.CELLS:
        for k in rp.HEADLINE:
            v = js["ablation"][cell][k]
            assert isinstance(v, float) and math.isfinite(v), (cell, k, v)
    for key in ("ours", "colmap_sparse"):
        assert all(isinstance(js[key][k], float) for k in rp.HEADLINE)
    # "ours" is the AB cell (both parts on); its runtime is timed separately, so it is not compared here
    assert {k: js["ours"][k] for k in rp.HEADLINE} == pytest.approx({k: js["ablation"]["AB"][k] for k in rp.HEADLINE})
    assert "skipped" in js["colmap_dense"] or js["colmap_dense"]["n_scenes"] == 1
    assert [r["n_views"] for r in js["view_sweep"]] == [2, 3]
    assert {"aggregation", "scale_recovery", "refinement", "fusion"} <= set(js["runtime_breakdown_s"])


def test_measured_claims_on_the_tiny_run(evaluated):
    _, s = evaluated
    ab = s["ablation"]
    # Refinement (B) makes the views agree: correspondence gaps shrink with either scale source.
    assert ab["AB"]["consistency_mm"] < 0.7 * ab["A"]["consistency_mm"]
    assert ab["B"]["consistency_mm"] < 0.7 * ab["none"]["consistency_mm"]
    # Dense fusion covers many times more of the surface than sparse SIFT points.
    assert s["ours"]["completeness_5mm"] > 5 * s["colmap_sparse"]["completeness_5mm"]
    assert s["checks"]["completeness_5mm_ratio_ours_over_colmap"] > 5
    # More views, more surface.
    sw = {r["n_views"]: r for r in s["view_sweep"]}
    assert sw[3]["completeness_5mm"] > sw[2]["completeness_5mm"]


def test_compare_colmap_on_an_exported_workspace(tmp_path):
    syn = make_tabletop_scene(3, SyntheticSceneConfig(n_views=3, width=256, height=144, azimuth_spread_deg=40.0,
                                                      elevation_range_deg=(45.0, 55.0)))
    cio.write_sparse_workspace(syn.scene, tmp_path / "ws")
    assert cmp.is_colmap_workspace(tmp_path / "ws")
    scene = cmp.load_colmap_workspace(tmp_path / "ws")
    assert all(v.depth is None for v in scene.views)  # a COLMAP workspace has no reference depth
    out = cmp.compare_colmap(scene, tmp_path / "out", progress=Progress(quiet=True))
    assert (tmp_path / "out" / "compare.json").exists() and (tmp_path / "out" / "compare.md").exists()
    assert out["ours"]["n_points"] > 10 * max(out["colmap_sparse"]["n_points"], 1)
    assert out["agreement"]["colmap_sparse_to_ours_median_mm"] < 10.0
    # COLMAP's own fusion of our refined depth agrees with our cloud.
    assert out["colmap_fusion_of_our_depth"]["median_distance_to_ours_mm"] < 3.0
    assert (tmp_path / "out" / "colmap_workspace" / "fused.ply").exists()


def test_compare_colmap_with_the_mvs_front_end_scores_against_exact_depth(tmp_path):
    syn = make_tabletop_scene(3, SyntheticSceneConfig(n_views=3, width=256, height=144, azimuth_spread_deg=40.0,
                                                      elevation_range_deg=(45.0, 55.0)))
    out = cmp.compare_colmap(syn.scene, tmp_path / "out", cmp.CompareConfig(frontend="mvs", export_workspace=False),
                             progress=Progress(quiet=True))
    assert out["ours"]["frontend"] == "mvs" and out["reference"] == "views' depth (exact)"
    ours, sparse = out["ours"], out["colmap_sparse"]
    assert ours["median_accuracy_mm"] < 2.0, ours
    assert ours["completeness_5mm"] > 5 * sparse["completeness_5mm"], (ours, sparse)
    with pytest.raises(InputError, match="unknown front end"):
        cmp.compare_colmap(syn.scene, tmp_path / "bad", cmp.CompareConfig(frontend="sgm"), progress=Progress(quiet=True))


def test_not_a_workspace_is_input_error(tmp_path):
    with pytest.raises(InputError, match="not a COLMAP workspace"):
        cmp.load_colmap_workspace(tmp_path)
    with pytest.raises(InputError, match="at least one synthetic seed"):
        rp.run_evaluation(tmp_path, rp.EvaluateConfig(seeds=()), Progress(quiet=True))
