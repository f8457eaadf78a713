"""COLMAP baselines (SIFT + fixed-pose triangulation on the CPU; PatchMatch when CUDA exists) vs exact geometry."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from mg_factor.errors import DegenerateError
from mg_factor.evaluation import colmap_baseline as cb
from mg_factor.types import Scene, View, depth_to_world, project, transform
from test_colmap_io import mesh_distance, render_box_scene


@pytest.fixture(scope="module")
def scene():
    return render_box_scene(n_views=3, H=240, W=320, f=300.0)


@pytest.fixture(scope="module")
def sparse(scene):
    return cb.run_colmap_sparse(scene)


def test_sparse_points_lie_on_the_true_surface(sparse):
    assert len(sparse) > 200, sparse.stats
    d = mesh_distance(sparse.points)
    assert np.median(d) < 5e-4 and np.mean(d < 0.005) > 0.97   # exact poses + SIFT: sub-mm
    assert set(sparse.timings) == {"extraction", "matching", "triangulation"}
    assert sparse.runtime_s > 0 and sparse.stats["verified_pairs"] >= 2


def test_sparse_observations_are_in_our_pixel_convention(scene, sparse):
    """Keypoints come back shifted by -0.5 px: they reproject onto their points with our K (sub-pixel)."""
    X = sparse.points[sparse.obs_point]
    err = np.empty(len(X))
    for k, v in enumerate(scene.views):
        sel = sparse.obs_view == k
        uv, _ = project(transform(v.T_cam_world, X[sel]), v.K)
        err[sel] = np.linalg.norm(uv - sparse.obs_uv[sel], axis=1)
    assert np.median(err) < 0.3 and np.max(err) < 4.0 + 1e-6  # 0.5 px offset would give ~0.7 px median


def test_segmentation_keeps_the_box_points_only(scene, sparse):
    masks = [v.instance_ids > 0 for v in scene.views]
    seg = cb.segment_cloud(sparse, scene, masks)
    assert 0 < len(seg) < len(sparse)
    on_box = (seg.points[:, 2] > 1e-3) | (np.abs(seg.points[:, 0]) < 0.052) & (np.abs(seg.points[:, 1]) < 0.042)
    assert np.mean(on_box) > 0.95
    assert np.all(np.isin(np.unique(seg.obs_point), np.arange(len(seg))))


def test_scores_against_the_reference_cloud(scene, sparse):
    ref = np.concatenate([depth_to_world(v.depth, v.K, v.T_world_cam)[v.depth > 0] for v in scene.views])
    m = cb.evaluate_baseline(sparse, scene, ref)
    assert m["median_accuracy_mm"] < 1.0 and m["precision_5mm"] > 0.97
    # Sparse SIFT covers a small share of the surface: completeness is low, and higher at 1 cm than at 5 mm.
    assert m["completeness_5mm"] < 0.5 and m["completeness_1cm"] >= m["completeness_5mm"]


def test_untextured_views_are_degenerate():
    base = render_box_scene(n_views=2, H=96, W=128, f=120.0)
    flat = Scene("flat", tuple(View(v.name, np.full_like(v.rgb, 128), v.K, v.T_world_cam) for v in base.views))
    with pytest.raises(DegenerateError, match="triangulated no points"):
        cb.run_colmap_sparse(flat)


@pytest.mark.skipif(pycolmap.has_cuda, reason="pycolmap has CUDA here: the dense baseline runs (gpu test)")
def test_dense_baseline_is_skipped_with_a_reason_without_cuda(scene):
    out = cb.run_colmap_dense(scene)
    assert len(out) == 0 and "CUDA" in out.skipped
    assert cb.evaluate_baseline(out, scene, np.zeros((1, 3))) == {"skipped": out.skipped}


@pytest.mark.gpu
@pytest.mark.skipif(not pycolmap.has_cuda, reason=cb.colmap_dense_unavailable() or "no CUDA")
def test_dense_baseline_on_exact_scene(scene):
    out = cb.run_colmap_dense(scene)
    assert not out.skipped and len(out) > 1000
    assert np.median(mesh_distance(out.points)) < 2e-3


DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "tabletop_box"


@pytest.mark.realdata
@pytest.mark.skipif(not DATA.is_dir(), reason=f"real capture not found at {DATA}")
def test_sparse_baseline_on_the_real_capture_matches_sensor_depth():
    from mg_factor.datasets.base import LoaderConfig
    from mg_factor.datasets.rgbd_sequence import RGBDSequenceConfig, load_rgbd_sequence

    scene = load_rgbd_sequence(DATA, [15, 25, 35], RGBDSequenceConfig(loader=LoaderConfig(long_side_px=320)))
    out = cb.run_colmap_sparse(scene)
    ref = np.concatenate([depth_to_world(v.depth, v.K, v.T_world_cam)[v.depth > 0] for v in scene.views])
    m = cb.score_cloud(out.points, ref)
    # Sensor depth has a few mm of noise and holes: COLMAP's points agree with it to a few mm.
    assert len(out) > 100 and m["median_accuracy_mm"] < 6.0 and m["precision_1cm"] > 0.7, m
