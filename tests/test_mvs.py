"""Multi-view stereo front end: exact synthetic depth, wide baselines, neighbour selection, diagnostics, GPU path."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from mg_factor.config import PipelineConfig
from mg_factor.datasets.sampling import NeighbourConfig, select_neighbours
from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
from mg_factor.errors import DegenerateError, InputError
from mg_factor.geometry import look_at
from mg_factor.frontends.mvs import MVSConfig, mvs_report, run_mvs_frontend
from mg_factor.pipeline import run_pipeline
from mg_factor.types import Scene

# Three views on an 80-degree azimuth arc at 40-45 degrees elevation: neighbours meet at 28-33 degrees,
# the outer pair at ~57. Procedural wood / object textures, shading and shadows: the real-looking texture.
WIDE = SyntheticSceneConfig(n_views=3, width=320, height=180, azimuth_spread_deg=80.0, azimuth_jitter_deg=0.0,
                            elevation_range_deg=(40.0, 45.0), distance_range_m=(0.5, 0.6))


@pytest.fixture(scope="module")
def wide_scene():
    return make_tabletop_scene(0, WIDE).scene


@pytest.fixture(scope="module")
def wide_result(wide_scene):
    return run_mvs_frontend(wide_scene, MVSConfig())


def test_wide_views_are_25_to_40_degrees_apart(wide_result):
    ang = wide_result.selection.angle_deg
    assert 25.0 <= ang[0, 1] <= 40.0 and 25.0 <= ang[1, 2] <= 40.0, ang


def test_verified_depth_matches_exact_depth(wide_scene, wide_result):
    for v, d in zip(wide_scene.views, wide_result.depth):
        ok = d > 0
        assert ok.mean() > 0.15, f"view {v.name}: only {ok.mean():.1%} with depth"
        err = np.abs(d[ok] - v.depth[ok])
        assert np.median(err) < 0.0015, f"view {v.name}: median error {np.median(err) * 1000:.2f} mm"
        assert np.mean(err < 0.005) > 0.9


def test_correspondences_land_on_the_true_reprojection(wide_scene, wide_result):
    from mg_factor.types import backproject, project, transform

    for m in wide_result.correspondences:
        vi, vj = wide_scene.views[m.i], wide_scene.views[m.j]
        z = vi.depth[m.uv_i[:, 1].astype(int), m.uv_i[:, 0].astype(int)]
        uv, _ = project(transform(vj.T_cam_world @ vi.T_world_cam, backproject(m.uv_i, z.astype(float), vi.K)), vj.K)
        err = np.linalg.norm(uv - m.uv_j, axis=1)
        assert len(m) > 500 and np.median(err) < 0.5 and np.mean(err < 2.0) > 0.9, (m.i, m.j, np.median(err))


def test_wide_capture_reconstructs_with_every_view_scaled_metric(wide_scene, wide_result):
    res = run_pipeline(wide_scene, wide_result.predictions, wide_result.correspondences,
                       replace(PipelineConfig(), fuse_unrefined=False))
    s = np.array(res.report["scale"]["per_view"])
    assert len(s) == 3 and np.all(np.abs(s - 1) < 0.01), s  # metric poses -> metric depth: s_i ~ 1
    assert res.report["metrics"]["refined"]["matched"]["median_abs_mm"] < 1.5
    assert res.report["metrics"]["fused"]["precision_5mm"] > 0.9


def test_report_has_per_view_and_per_pair_diagnostics(wide_scene, wide_result):
    rep = mvs_report(wide_scene, wide_result)
    assert [v["view"] for v in rep["views"]] == [v.name for v in wide_scene.views]
    for v in rep["views"]:
        assert 0.15 < v["depth_fraction"] <= 1 and v["n_matches"] > 0 and "warning" not in v
    assert sum(p["n_matches"] for p in rep["pairs"]) == rep["n_correspondences"]


def test_textureless_view_is_reported_thinly_supported(wide_scene):
    views = list(wide_scene.views)
    views[2] = replace(views[2], rgb=np.full_like(views[2].rgb, 128))
    res = run_mvs_frontend(Scene("flat", tuple(views)), MVSConfig(coarse_long_side_px=96))
    rep = mvs_report(Scene("flat", tuple(views)), res)
    assert rep["views"][2]["depth_fraction"] < 0.01
    assert any(views[2].name in w and "thinly supported" in w for w in rep["warnings"])


def _at(azimuth_deg, radius=0.5, height=0.5):
    a = np.deg2rad(azimuth_deg)
    return look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), np.zeros(3))


K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])


def test_neighbour_selection_excludes_narrow_and_wide_pairs_with_reasons():
    T = [_at(0.0), _at(1.0), _at(15.0), look_at(np.array([-0.5, 0.3, 0.5]), np.zeros(3))]
    sel = select_neighbours(T, [K] * 4, (240, 320), ["a", "b", "c", "d"], NeighbourConfig(max_neighbours=3))
    reasons = {(i, j): r for i, j, r in sel.excluded}
    assert (0, 1) in reasons and "too narrow" in reasons[(0, 1)]  # ~1 degree apart
    assert (0, 3) in reasons and "too wide" in reasons[(0, 3)]    # opposite side
    assert 1 not in sel.neighbours[0] and 3 not in sel.neighbours[0] and 2 in sel.neighbours[0]
    assert all(i not in nb for i, nb in enumerate(sel.neighbours))


def test_neighbours_prefer_a_useful_angle_over_a_tiny_one():
    T = [_at(0.0), _at(4.0), _at(20.0)]
    sel = select_neighbours(T, [K] * 3, (240, 320))
    assert sel.neighbours[0][0] == 2  # 20 degrees of azimuth beats 4


def test_view_without_any_neighbour_is_a_clear_error(wide_scene):
    v = wide_scene.views
    T = v[0].T_world_cam.copy()
    T[0, 3] += 0.001  # 1 mm from view 0: too narrow to triangulate
    far = replace(v[2], T_world_cam=T)
    with pytest.raises(DegenerateError, match="no usable neighbour"):
        run_mvs_frontend(Scene("s", (v[0], far)), MVSConfig())


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA present: the CPU-only error cannot happen")
def test_cuda_request_without_cuda_is_a_clear_error(wide_scene):
    with pytest.raises(InputError, match="no CUDA device"):
        run_mvs_frontend(wide_scene, MVSConfig(device="cuda"))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_path_matches_cpu(wide_scene, wide_result):
    gpu = run_mvs_frontend(wide_scene, MVSConfig(device="cuda"))
    for v, dc, dg in zip(wide_scene.views, wide_result.depth, gpu.depth):
        both = (dc > 0) & (dg > 0)
        assert both.sum() > 0.8 * (dc > 0).sum()
        assert np.median(np.abs(dc[both] - dg[both])) < 2e-4
        ok = dg > 0
        assert np.median(np.abs(dg[ok] - v.depth[ok])) < 0.0015


def test_cpu_warps_sample_what_grid_sample_samples(wide_scene):
    """The CPU fast paths (plane homographies by cv2.warpPerspective, per-pixel maps by cv2.remap) read the same
    image values as torch's grid_sample path (used on CUDA), up to OpenCV's 1/32-pixel bilinear weights."""
    import mg_factor.frontends.mvs as M

    cfg, dev = MVSConfig(), torch.device("cpu")
    lev = M._pyramid(wide_scene, cfg, dev)[-1]
    wp = M._warps(wide_scene, lev, 0, [1], dev)[0]
    K_inv = np.linalg.inv(lev.K[0])
    rays = torch.einsum("ij,jhw->ihw", torch.from_numpy(K_inv.astype(np.float32)), lev.rays)
    for nrm in M._normals(cfg):
        fac = torch.einsum("i,ihw->hw", torch.from_numpy(nrm.astype(np.float32)), rays) / float(nrm[2])
        planes = M._Planes(torch.linspace(1 / 0.8, 1 / 0.4, 6), fac, nrm @ K_inv / float(nrm[2]))
        S_ref, ok_ref = M._warped_grid(lev, wp, planes.dense())
        assert ok_ref.float().mean() > 0.99
        for S, ok in (M._warped_planes(lev, wp, planes), M._warped_remap(lev, wp, planes.dense())):
            assert ok is None or torch.equal(ok, ok_ref)
            diff = (S - S_ref).abs()[ok_ref]
            assert float(diff.max()) < 0.02 and float(diff.mean()) < 1e-3, (nrm, float(diff.max()), float(diff.mean()))


def test_depth_read_is_bilinear_on_a_surface_and_nearest_across_an_edge():
    import mg_factor.frontends.mvs as M

    yy, xx = torch.meshgrid(torch.arange(8.0), torch.arange(10.0), indexing="ij")
    plane = 2.0 + 0.001 * xx + 0.0005 * yy  # inverse depth, smooth: the 4 neighbours agree to 0.1 %
    u, v = torch.tensor([[2.3, 6.75]]), torch.tensor([[4.6, 1.2]])
    val, uu, vv = M._read_depth(plane, u, v, 0.01)
    assert torch.allclose(val, 2.0 + 0.001 * u + 0.0005 * v, atol=1e-6) and torch.equal(uu, u) and torch.equal(vv, v)
    step = torch.where(xx < 5, torch.full_like(xx, 2.0), torch.full_like(xx, 1.0))  # a depth edge at x = 4.5
    val, uu, vv = M._read_depth(step, torch.tensor([[4.4, 4.6]]), torch.tensor([[3.2, 3.2]]), 0.01)
    assert val.tolist() == [[2.0, 1.0]] and uu.tolist() == [[4.0, 5.0]] and vv.tolist() == [[3.0, 3.0]]


def test_threads_give_the_serial_result(wide_scene, wide_result):
    serial = run_mvs_frontend(wide_scene, MVSConfig(workers=1))
    for a, b in zip(serial.depth, wide_result.depth):
        assert np.array_equal(a, b)
    assert [len(c) for c in serial.correspondences] == [len(c) for c in wide_result.correspondences]


DATA = __import__("pathlib").Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "tabletop_box").is_dir(), reason="../shared/data/tabletop_box is absent")
def test_tabletop_box_mvs_depth_is_metric_and_every_view_supported():
    """Measured (5 views, 512x384): s_i = 1 +- 4e-4, 20-31 % of each view's pixels with a verified depth,
    refined median error 4.85 mm on the matched pixels, fused precision @ 5 mm 0.78, completeness 0.20."""
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct

    res = run_reconstruct(str(DATA / "tabletop_box"), ReconstructConfig(frontend="mvs", n_views=5))
    s = np.array(res.report["scale"]["per_view"])
    assert np.all(np.abs(s - 1) < 1e-3), s
    fr = res.report["frontend"]
    assert all(v["depth_fraction"] > 0.15 and v["n_triangulated"] >= 100 for v in fr["views"]), fr["views"]
    assert res.report["metrics"]["refined"]["matched"]["median_abs_mm"] < 5.2  # README: 4.85 mm
    assert res.report["metrics"]["refined"]["fused"]["median_abs_mm"] < 5.6   # README: 5.3 mm
    assert res.report["metrics"]["fused"]["precision_5mm"] > 0.7


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "tabletop_box").is_dir(), reason="../shared/data/tabletop_box is absent")
@pytest.mark.parametrize("n_views, max_matched_mm, max_fused_mm", [(5, 3.9, 4.2), (8, 4.7, 4.6)])
def test_tabletop_box_mvs_with_refined_poses_verifies_more_and_closer_to_the_sensor(n_views, max_matched_mm,
                                                                                     max_fused_mm):
    """--refine-poses (512 px), measured against the supplied poses in the same run: refined median on the
    matched / fused pixels, 5 views 4.85 / 5.28 -> 3.68 / 3.92 mm, 8 views 5.26 / 5.30 -> 4.50 / 4.41 mm; fused
    precision @ 5 mm 0.78 -> 0.85 and 0.85 -> 0.90; verified pixels (sum of the views' shares) 1.30 -> 1.48 at
    5 views; completeness @ 5 mm 0.20 -> 0.21."""
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct

    runs = {rp: run_reconstruct(str(DATA / "tabletop_box"), ReconstructConfig(frontend="mvs", n_views=n_views,
                                                                                refine_poses=rp))
            for rp in (False, True)}
    assert runs[True].report["pose_refinement"]["applied"] and not runs[False].report["pose_refinement"]["applied"]
    m = {rp: r.report["metrics"] for rp, r in runs.items()}
    assert m[True]["refined"]["matched"]["median_abs_mm"] < min(max_matched_mm,
                                                                m[False]["refined"]["matched"]["median_abs_mm"] - 0.5)
    assert m[True]["refined"]["fused"]["median_abs_mm"] < min(max_fused_mm,
                                                              m[False]["refined"]["fused"]["median_abs_mm"] - 0.5)
    assert m[True]["fused"]["precision_5mm"] > m[False]["fused"]["precision_5mm"] + 0.04
    verified = {rp: sum(v["depth_fraction"] for v in r.report["frontend"]["views"]) for rp, r in runs.items()}
    assert verified[True] > 1.1 * verified[False], verified
    compl = {rp: m[rp]["fused"]["completeness_5mm"] for rp in m}   # README: unchanged, 0.20 -> 0.21
    assert abs(compl[True] - compl[False]) < 0.03, compl


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "graspnet").is_dir(), reason="../shared/data/graspnet is absent")
def test_graspnet_both_cameras_mvs_depth_is_metric():
    """GraspNet scene_0000, views 16 and 135 of both cameras (512 px): the README's figures, as measured."""
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct

    res = run_reconstruct(str(DATA / "graspnet"), ReconstructConfig(frontend="mvs", camera="both"))
    s = np.array(res.report["scale"]["per_view"])
    assert len(s) == 4 and np.all(np.abs(s - 1) < 1e-3), s
    m = res.report["metrics"]
    assert m["refined"]["matched"]["median_abs_mm"] < 5.6  # README: 5.3 mm
    assert m["refined"]["fused"]["median_abs_mm"] < 5.0    # README: 4.7 mm
    assert m["fused"]["precision_5mm"] > 0.85 and m["fused"]["completeness_5mm"] > 0.4, m["fused"]



@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.parametrize("capture, camera, n_views, ratio, max_acc_mm, refine_poses", [
    ("graspnet", "both", 2, 6.0, 2.5, False),      # measured: completeness 0.437 vs 0.053 (8.2x), accuracy 1.91 vs 1.69 mm
    ("tabletop_box", "realsense", 5, 3.0, 3.0, False),  # measured: 0.198 vs 0.053 (3.7x), 2.37 vs 2.24 mm
    ("tabletop_box", "realsense", 5, 3.0, 2.1, True),   # --refine-poses: 0.207 vs 0.055 (3.7x), 1.91 vs 2.02 mm
])
def test_mvs_against_colmap_sparse_on_the_same_frames(tmp_path, capture, camera, n_views, ratio, max_acc_mm,
                                                      refine_poses):
    """The README's comparison with COLMAP sparse (fused completeness @ 5 mm, median point accuracy)."""
    from mg_factor.apps.compare import CompareConfig, compare_colmap
    from mg_factor.datasets.base import LoaderConfig, open_capture
    from mg_factor.datasets.sampling import choose_view_ids
    from mg_factor.progress import Progress

    if not (DATA / capture).is_dir():
        pytest.skip(f"../shared/data/{capture} is absent")
    loader = open_capture(str(DATA / capture), "auto", camera, LoaderConfig(long_side_px=512))
    scene = loader.load(choose_view_ids(loader, None, n_views, 0))
    out = compare_colmap(scene, tmp_path, CompareConfig(frontend="mvs", export_workspace=False,
                                                        refine_poses=refine_poses), Progress(quiet=True))
    ours, sparse = out["ours"], out["colmap_sparse"]
    assert ours["completeness_5mm"] > ratio * sparse["completeness_5mm"], (ours, sparse)
    assert ours["median_accuracy_mm"] < max_acc_mm, ours
    if refine_poses:  # with poses that fit the images, our points are the closer ones to the sensor
        assert out["pose_refinement"]["applied"]
        assert ours["median_accuracy_mm"] < sparse["median_accuracy_mm"], (ours, sparse)


def test_flow_matches_are_independent_of_the_mvs_depth_and_land_on_the_truth(wide_scene, wide_result):
    from mg_factor.types import backproject, project, transform

    res = run_mvs_frontend(wide_scene, MVSConfig(matches="flow"))
    assert [np.array_equal(a, b) for a, b in zip(res.depth, wide_result.depth)] == [True] * 3  # same depth
    flow = [p for p in res.diagnostics["pairs"] if p["matcher"] == "flow"]
    assert len(flow) >= 2 and sum(p["n_matches"] for p in res.diagnostics["pairs"]) == \
        sum(len(c) for c in res.correspondences)
    for m in res.correspondences:
        vi, vj = wide_scene.views[m.i], wide_scene.views[m.j]
        z = vi.depth[m.uv_i[:, 1].astype(int), m.uv_i[:, 0].astype(int)]
        uv, _ = project(transform(vj.T_cam_world @ vi.T_world_cam, backproject(m.uv_i, z.astype(float), vi.K)), vj.K)
        assert len(m) > 300 and np.median(np.linalg.norm(uv - m.uv_j, axis=1)) < 0.5, (m.i, m.j)
    # The flow's j-side positions are not the MVS depth's reprojections: new evidence for the refinement.
    d = {(c.i, c.j): c for c in wide_result.correspondences}
    f = [c for c in res.correspondences if (c.i, c.j) in d and not np.array_equal(c.uv_j, d[(c.i, c.j)].uv_j)]
    assert f
    out = run_pipeline(wide_scene, res.predictions, res.correspondences, replace(PipelineConfig(), fuse_unrefined=False))
    s = np.array(out.report["scale"]["per_view"])
    assert np.all(np.abs(s - 1) < 0.01), s
    assert out.report["metrics"]["refined"]["matched"]["median_abs_mm"] < 1.5


def test_unknown_matches_mode_is_refused():
    with pytest.raises(InputError, match="matches"):
        MVSConfig(matches="sift")


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.parametrize("capture, camera, max_matched_mm, max_fused_mm", [
    ("graspnet", "both", 4.5, 3.5),          # measured: 4.00 / 3.04 mm (depth-derived matches: 5.33 / 4.74)
    ("tabletop_box", "realsense", 5.0, 4.7),  # measured: 4.67 / 4.49 mm (depth-derived matches: 4.85 / 5.28)
])
def test_mvs_with_flow_matches_on_real_captures(capture, camera, max_matched_mm, max_fused_mm):
    """--mvs-matches flow: the README's figures (refined median against sensor depth, matched / fused)."""
    from mg_factor.apps.reconstruct import ReconstructConfig, run_reconstruct

    if not (DATA / capture).is_dir():
        pytest.skip(f"../shared/data/{capture} is absent")
    res = run_reconstruct(str(DATA / capture), ReconstructConfig(frontend="mvs", camera=camera, n_views=5,
                                                                 mvs=MVSConfig(matches="flow")))
    m = res.report["metrics"]
    assert m["refined"]["matched"]["median_abs_mm"] < max_matched_mm
    assert m["refined"]["fused"]["median_abs_mm"] < max_fused_mm
    assert m["refined"]["matched"]["median_abs_mm"] < m["scaled"]["matched"]["median_abs_mm"] - 0.5
