"""`mg-factor reconstruct` end to end on the real captures (RGB only; sensor depth used only for metrics),
the table-plane metric, and the one-line errors a user sees for a wrong folder.

Measured on a 2-core machine (defaults: stereo SGBM prediction, DIS-flow correspondences on a 2 px grid):

| capture | pixels | median |dz| mm scaled -> refined | share < 1 cm scaled -> refined | reconstruct total |
|---|---|---|---|---|
| GraspNet scene_0000, views 16+135, RealSense+Kinect | 43985 | 5.63 -> 4.02 | 0.700 -> 0.797 | ~3 s (8 s wall) |
| tabletop_box, 5 coverage-sampled views (seed 0)      | 50254 | 5.01 -> 4.70 | 0.720 -> 0.762 | ~13 s (19 s wall) |

(table from the uncoupled graph; with the coupled MAP graph, bench/measure_estimator.py --families --real:
GraspNet 5.63 -> 4.01 mm, tabletop_box 5.01 -> 4.25 mm; sensor-noise calibration, 2-sigma coverage on the fused
pixels with the sensor's noise added: 0.80 and 0.67, sigma alone 0.32 and 0.50.)
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mg_factor.cli import main
from mg_factor.evaluation.metrics import table_plane_residual
from mg_factor.types import DepthMaps, Scene, View

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
GRASPNET, BOX = DATA / "graspnet", DATA / "tabletop_box"


def reconstruct(tmp_path, *args) -> dict:
    out = tmp_path / "out"
    assert main(["reconstruct", *map(str, args), "--out", str(out), "--quiet"]) == 0
    return json.loads((out / "report.json").read_text())


def assert_refinement_improves(report, max_refined_mm, min_refined_acc):
    m = report["metrics"]
    before, after = m["scaled"]["matched"], m["refined"]["matched"]
    assert before["n_pixels"] == after["n_pixels"] > 5000
    assert after["median_abs_mm"] < before["median_abs_mm"] - 0.1, (before, after)
    assert after["acc_1cm"] > before["acc_1cm"] + 0.02, (before, after)
    assert after["median_abs_mm"] < max_refined_mm and after["acc_1cm"] > min_refined_acc
    assert m["refined"]["consistency_mm"] < m["scaled"]["consistency_mm"]
    # Stereo depth is metric already (metric poses): triangulation scales stay within 2 % of 1.
    assert np.allclose(report["scale"]["per_view"], 1.0, atol=0.02)
    # Calibration against sensor depth with the sensor's own noise (from its cross-view disagreement) added:
    # the sensor is 0.6-1.0 % of depth; counting it raises the coverage (measured 0.67 / 0.80, sigma alone
    # 0.50 / 0.32 on tabletop_box / GraspNet)
    cal = report["uncertainty"]["sensor_calibration"]
    assert 0.002 < cal["sigma_sensor_rel"] < 0.02 and cal["n_pixels"] > 5000
    assert cal["coverage_2sigma_with_sensor"] > cal["coverage_2sigma"] + 0.1
    assert cal["coverage_2sigma_with_sensor"] > 0.6


@pytest.mark.realdata
@pytest.mark.skipif(not GRASPNET.is_dir(), reason=f"GraspNet sample not found at {GRASPNET}")
def test_graspnet_both_cameras(tmp_path):
    r = reconstruct(tmp_path, GRASPNET, "--camera", "both", "--view-ids", "16,135")
    assert r["views"] == ["realsense_0016", "kinect_0016", "realsense_0135", "kinect_0135"]
    assert_refinement_improves(r, max_refined_mm=4.5, min_refined_acc=0.77)
    # The 57-degree pairs are dropped with their reason (rectified stereo cannot handle them).
    dropped = r["frontend"]["dropped_pairs"]
    assert len(dropped) == 4 and all("differ by 57 deg" in d["reason"] for d in dropped)
    assert r["frontend"]["matcher"] == "flow" and r["frontend"]["n_correspondences"] < 4 * 20000
    # Table plane (z = 0 in the table frame): a few mm on the low-texture table; sensor ~3 mm on the same pixels.
    tp = r["metrics"]["table_plane"]
    assert tp["n_points"] > 300 and tp["median_abs_mm"] < 10 and tp["sensor_median_abs_mm"] < 5
    assert r["metrics"]["table_plane_scaled"]["n_points"] == tp["n_points"]
    assert r["metrics"]["confident_pixels"]["refined"]["median_abs_mm"] < \
        r["metrics"]["confident_pixels"]["scaled"]["median_abs_mm"]


@pytest.mark.realdata
@pytest.mark.skipif(not BOX.is_dir(), reason=f"tabletop_box capture not found at {BOX}")
def test_tabletop_box_five_sampled_views(tmp_path):
    r = reconstruct(tmp_path, BOX, "--views", "5", "--seed", "0")
    assert len(r["views"]) == 5
    assert_refinement_improves(r, max_refined_mm=4.6, min_refined_acc=0.74)   # measured 4.25 mm
    assert "table_plane" not in r["metrics"]  # no labels, world frame is not the table
    # Correspondence budget: was ~1M raw matches and 160 s of refinement at a 1 px grid (124k now).
    # (the wall-time goals of these two runs are in bench/bench_walltime.py)
    assert r["correspondences"]["n_raw"] < 200000


def test_table_plane_residual_on_a_tilted_plane():
    """Camera 0.5 m above the table looking down; estimated depth is 1 % long, so points sit below z = 0."""
    H, W = 40, 60
    K = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # z_cam = -z_world
    T[2, 3] = 0.5
    depth = np.full((H, W), 0.5, np.float32)
    labels = np.zeros((H, W), np.int32)
    labels[:, :10] = 1  # an "object": not counted
    sensor = depth.copy()
    sensor[:5] = 0.9  # label 0 but far off the plane (rig / floor): excluded by the sensor band
    views = tuple(View(f"v{k}", np.zeros((H, W, 3), np.uint8), K, T, depth=sensor, instance_ids=labels)
                  for k in range(2))
    scene = Scene("plane", views)
    est = DepthMaps((depth * 1.01,) * 2, (np.ones((H, W)),) * 2)
    masks = [np.ones((H, W), bool)] * 2
    r = table_plane_residual(scene, est, masks)
    assert r["n_points"] == 2 * (H - 5) * (W - 10)
    assert np.isclose(r["median_z_mm"], -5.0, atol=1e-3) and np.isclose(r["rms_mm"], 5.0, atol=1e-3)
    assert r["sensor_median_abs_mm"] < 1e-6
    unlabelled = Scene("p", tuple(View(v.name, v.rgb, K, T, depth=sensor) for v in views))
    assert table_plane_residual(unlabelled, est, masks) is None


def test_not_a_scene_gives_one_line(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("x")
    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mg-factor reconstruct: error:") and str(tmp_path) in err[0]


@pytest.mark.realdata
@pytest.mark.skipif(not GRASPNET.is_dir(), reason=f"GraspNet sample not found at {GRASPNET}")
def test_missing_camera_poses_gives_one_line(tmp_path, capsys):
    import shutil

    scene = tmp_path / "scene_0000"
    src = GRASPNET / "scenes" / "scene_0000"
    shutil.copytree(src / "realsense", scene / "realsense", ignore=shutil.ignore_patterns("rectangle_grasp"))
    (scene / "realsense" / "camera_poses.npy").unlink()
    assert main(["reconstruct", str(scene), "--format", "graspnet", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "camera_poses.npy" in err[0], err


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "tabletop_box").is_dir(), reason="../shared/data/tabletop_box is absent")
def test_refined_poses_leave_sgbm_refined_depth_unchanged_at_8_views():
    """Why --refine-poses is not the default (README, Real captures): with SGBM at 8 views, measured against the
    supplied poses: scaled median on the matched pixels 6.08 -> 4.70 mm, refined 4.67 -> 4.65 mm. The depth
    graph already absorbs what the supplied poses get wrong."""
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct

    m = {rp: run_reconstruct(str(DATA / "tabletop_box"), ReconstructConfig(n_views=8, refine_poses=rp))
         .report["metrics"] for rp in (False, True)}
    scaled = {rp: m[rp]["scaled"]["matched"]["median_abs_mm"] for rp in m}
    refined = {rp: m[rp]["refined"]["matched"]["median_abs_mm"] for rp in m}
    assert scaled[True] < scaled[False] - 1.0, scaled
    assert abs(refined[True] - refined[False]) < 0.3 and refined[False] < 5.0, refined
