"""Two-stage refinement on tiny exact-geometry fixtures (planes seen by 3 cameras): accuracy vs ground
truth, Stage II vs Stage I, pose refinement, degenerate inputs."""
from __future__ import annotations

import numpy as np
import pytest

from mg_factor.errors import DegenerateError
from mg_factor.evaluation.metrics import depth_metrics, match_masks
from mg_factor.factors import fixtures as fx
from mg_factor.refine import RefineConfig, refine_depths
from mg_factor.types import Correspondences, DepthMaps, Scene, View


@pytest.fixture(scope="module")
def case():
    scene = fx.make_plane_scene(3, H=96, W=128, seed=0)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.003, seed=1)
    m = fx.exact_correspondences(scene, stride=2, noise_px=0.2, outlier_share=0.03, seed=2, both_orders=True)
    return scene, DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z)), m


def test_pixel_mode_meets_accuracy_bars(case):
    scene, dz, m = case
    masks = match_masks(m, len(scene), scene.hw)
    r = refine_depths(scene, dz, m, RefineConfig())
    before = depth_metrics(scene, dz, m, masks)
    after = depth_metrics(scene, r.depth_refined, m, masks)
    assert after["consistency_mm"] <= before["consistency_mm"] / 3
    assert after["abs_rel"] <= 0.7 * before["abs_rel"]
    st = r.stats
    assert st["after_stage2"]["reproj_median_px"] < st["after_stage1"]["reproj_median_px"] < st["before"]["reproj_median_px"]
    assert st["iterations"]["stage1"] < 100 and st["iterations"]["stage2"] < 100   # stopped on convergence
    assert st["n_variables"] > 1000


def test_superpixel_mode_reduces_smooth_error(case):
    scene, dz, m = case
    masks = match_masks(m, len(scene), scene.hw)
    r = refine_depths(scene, dz, m, RefineConfig(mode="superpixel", superpixel_method="grid", n_superpixels=48))
    before = depth_metrics(scene, dz, m, masks)
    after = depth_metrics(scene, r.depth_refined, m, masks)
    assert after["abs_rel"] < 0.8 * before["abs_rel"]
    assert after["consistency_mm"] < before["consistency_mm"]


def test_gtsam_and_scipy_solvers_agree(case):
    scene, dz, m = case
    a = refine_depths(scene, dz, m, RefineConfig())
    b = refine_depths(scene, dz, m, RefineConfig(solver="scipy"))
    assert np.max(np.abs(a.depth_refined.depth[0] - b.depth_refined.depth[0])) < 1e-4


def test_pose_refinement_moves_poses_towards_truth():
    scene = fx.make_plane_scene(3, H=72, W=96, seed=3)
    m = fx.exact_correspondences(scene, stride=2, noise_px=0.2, seed=4, both_orders=True)
    Z = fx.perturb_depth(scene, smooth_rel=0.01, seed=5)
    rng = np.random.default_rng(6)
    import gtsam
    noisy = []
    for k, v in enumerate(scene.views):
        T = v.T_world_cam.copy()
        if True:    # 1 cm / 1 deg on every view
            xi = np.r_[rng.normal(size=3), rng.normal(size=3)]
            xi[:3] *= np.deg2rad(1.0) / np.linalg.norm(xi[:3])
            xi[3:] *= 0.01 / np.linalg.norm(xi[3:])
            T = gtsam.Pose3(T).retract(xi).matrix()
        noisy.append(View(v.name, v.rgb, v.K, T, v.depth, v.instance_ids, True))
    noisy_scene = Scene("noisy", tuple(noisy))
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    r = refine_depths(noisy_scene, dz, m, RefineConfig(pose_sigma=(np.deg2rad(1.0), 0.01)))

    def err(Ts):
        e = []
        for T, v in zip(Ts, scene.views):
            d = gtsam.Pose3(v.T_world_cam).localCoordinates(gtsam.Pose3(T))
            e.append(np.linalg.norm(d[3:]) + 0.01 * np.linalg.norm(d[:3]) / np.deg2rad(1.0))
        return np.array(e)
    before, after = err([v.T_world_cam for v in noisy]), err(r.T_world_cam_refined)
    assert after.sum() < before.sum()


def test_view_without_matches_is_kept_and_logged(case):
    scene, dz, m = case
    only01 = [c for c in m if {c.i, c.j} == {0, 1}]
    r = refine_depths(scene, dz, only01, RefineConfig())
    assert r.stats["views_without_matches"] == [scene.views[2].name]
    assert np.array_equal(r.depth_refined.depth[2], dz.depth[2])


def test_disconnected_view_groups_are_solved_per_group():
    scene = fx.make_plane_scene(4, H=72, W=96, seed=0)
    m = [c for c in fx.exact_correspondences(scene, stride=2, seed=1) if (c.i, c.j) in ((0, 1), (2, 3))]
    Z = fx.perturb_depth(scene, smooth_rel=0.02, seed=2)
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    r = refine_depths(scene, dz, m, RefineConfig())
    assert len(r.stats["view_groups"]) == 2
    masks = match_masks(m, len(scene), scene.hw)
    assert depth_metrics(scene, r.depth_refined, m, masks)["abs_rel"] < depth_metrics(scene, dz, m, masks)["abs_rel"]


def test_all_zero_weights_raise(case):
    scene, dz, m = case
    zero = [Correspondences(c.i, c.j, c.uv_i, c.uv_j, np.zeros(len(c))) for c in m]
    with pytest.raises(DegenerateError, match="Q = 0"):
        refine_depths(scene, dz, zero, RefineConfig())


def test_pure_rotation_pair_is_unobservable():
    base = fx.make_plane_scene(2, H=72, W=96, seed=0)
    v0 = base.views[0]
    import gtsam
    T1 = gtsam.Pose3(v0.T_world_cam).compose(gtsam.Pose3(gtsam.Rot3.Yaw(0.05), np.zeros(3))).matrix()
    scene = Scene("rot", (v0, View("r", v0.rgb, v0.K, T1)))
    uv = np.array([[40.0, 30.0], [50.0, 40.0], [60.0, 35.0]])
    m = [Correspondences(0, 1, uv, uv + 1.0, np.full(3, 5.0))]
    Z = [v0.depth, v0.depth]
    with pytest.raises(DegenerateError, match="parallax"):
        refine_depths(scene, DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z)), m, RefineConfig())


def test_both_orders_are_deduplicated(case):
    scene, dz, m = case
    doubled = list(m) + [c.swapped() for c in m]
    r = refine_depths(scene, dz, doubled, RefineConfig())
    assert r.stats["dropped"]["duplicates"] >= sum(len(c) for c in m)
