"""Joint pose + depth refinement (``RefineConfig.pose_sigma``) on a rendered tabletop scene with noisy poses,
and the pieces that make it right and fast: the Stage II similarity gauge, the closed-form depth elimination
onto the poses (Schur complement), the prior-optimal gauge alignment."""
from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from mg_factor.factors import fixtures as fx
from mg_factor.factors import linear
from mg_factor.factors import solver as fsolver
from mg_factor.refine import RefineConfig, build_graph, refine_depths
from mg_factor.types import DepthMaps, Scene

POSE_SIGMA = (np.deg2rad(1.0), 0.01)


def _perturb(T: np.ndarray, rng, rot_rad: float, trans_m: float) -> np.ndarray:
    """World-frame perturbation of exactly rot_rad about a random axis and trans_m along a random direction."""
    w = rng.normal(size=3)
    t = rng.normal(size=3)
    out = T.copy()
    out[:3, :3] = gtsam.Rot3.Expmap(w * rot_rad / np.linalg.norm(w)).matrix() @ T[:3, :3]
    out[:3, 3] += t * trans_m / np.linalg.norm(t)
    return out


def _pose_errors(Ts, truth) -> np.ndarray:
    """(N, 2): rotation error in degrees, translation error in mm, per view."""
    out = []
    for T, v in zip(Ts, truth.views):
        dR = T[:3, :3] @ v.T_world_cam[:3, :3].T
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        out.append((ang, 1e3 * np.linalg.norm(T[:3, 3] - v.T_world_cam[:3, 3])))
    return np.array(out)


def _depth_error_mm(depth: DepthMaps, truth: Scene, masks) -> float:
    e = []
    for k, v in enumerate(truth.views):
        ok = masks[k] & (depth.depth[k] > 0) & (v.depth > 0)
        e.append(np.abs(depth.depth[k][ok] - v.depth[ok]))
    return float(np.median(np.concatenate(e)) * 1e3)


def _consistency_mm(depth: DepthMaps, scene: Scene, matches, poses) -> float:
    from mg_factor.evaluation.metrics import consistency_mm
    return consistency_mm(scene, depth, matches, poses)


@pytest.fixture(scope="module")
def tabletop():
    """5 views of a rendered tabletop (256 x 144), simulated front end, every pose off by 1 cm and 1 degree;
    the pipeline up to scale recovery ran on the noisy poses (as a user with uncertain poses would)."""
    from mg_factor.config import PipelineConfig
    from mg_factor.datasets.synthetic import SyntheticSceneConfig, make_tabletop_scene
    from mg_factor.frontends.simulator import (SimulatorConfig, all_ordered_pairs, simulate_correspondences,
                                               simulate_predictions)
    from mg_factor.pipeline import run_pipeline
    truth = make_tabletop_scene(0, SyntheticSceneConfig(n_views=5, width=256, height=144)).scene
    pairs = all_ordered_pairs(len(truth))
    preds = simulate_predictions(truth, pairs, SimulatorConfig(), 0)
    matches = simulate_correspondences(truth, pairs, SimulatorConfig(), 0)
    rng = np.random.default_rng(0)
    noisy = Scene(truth.name, tuple(replace(v, T_world_cam=_perturb(v.T_world_cam, rng, *POSE_SIGMA))
                                    for v in truth.views))
    cfg = PipelineConfig(refine=RefineConfig(pose_sigma=POSE_SIGMA), run_refinement=False, fuse_unrefined=False)
    res = run_pipeline(noisy, preds, matches, cfg)
    return truth, noisy, res.depth_scaled, res.matches


def test_noisy_poses_are_refined_towards_truth_and_depth_improves(tabletop):
    truth, noisy, depth, matches = tabletop
    r = refine_depths(noisy, depth, matches, RefineConfig(pose_sigma=POSE_SIGMA))
    before = _pose_errors([v.T_world_cam for v in noisy.views], truth)
    after = _pose_errors(r.T_world_cam_refined, truth)
    np.testing.assert_allclose(before, [[1.0, 10.0]] * len(truth), rtol=1e-6)
    # every view, both rotation and translation, closer to the truth than the noisy input
    assert np.all(after[:, 0] < before[:, 0]) and np.all(after[:, 1] < before[:, 1]), after
    # and by a clear margin on average (measured: ~0.3 deg, ~6.6 mm; the remaining error is the gauge, which
    # only the pose priors see: the similarity of the truth closest to the noisy poses)
    assert after[:, 0].mean() < 0.6 and after[:, 1].mean() < 8.5, after
    # the geometry itself is recovered: up to a similarity, camera centres match the truth to < 1 mm
    C = np.array([T[:3, 3] for T in r.T_world_cam_refined])
    C_true = np.array([v.T_world_cam[:3, 3] for v in truth.views])
    sim = gtsam.Similarity3.Align(list(zip(C_true, C)))                  # C_true ~ sim(C)
    assert np.max(np.linalg.norm(np.array([sim.transformFrom(c) for c in C]) - C_true, axis=1)) < 1e-3
    # no scale drift (the bug this guards against grew the scene by 44 %)
    assert abs(sim.scale() - 1) < 0.02
    # depth: closer to the exact depth at the refined pixels, and consistent across views
    masks = [m > 0 for m in r.graph.vars.var_maps(np.ones(r.graph.vars.n_vars))]
    e0, e2 = _depth_error_mm(depth, truth, masks), _depth_error_mm(r.depth_refined, truth, masks)
    assert e2 < 0.5 * e0, (e0, e2)
    c0 = _consistency_mm(depth, noisy, matches, [v.T_world_cam for v in noisy.views])
    c2 = _consistency_mm(r.depth_refined, noisy, matches, r.T_world_cam_refined)
    c2_true = _consistency_mm(r.depth_refined, truth, matches, [v.T_world_cam for v in truth.views])
    assert c2 < c0 / 5 and c2_true < c0 / 2, (c0, c2, c2_true)


def _plane_graph(n_views: int, H: int, W: int, stride: int, pairs=None):
    """(graph, stats) of ``build_graph`` with free poses on a plane scene: exact matches with 0.3 px noise
    (only between the view pairs in ``pairs`` when given) and a smooth 2 % depth error."""
    scene = fx.make_plane_scene(n_views, H=H, W=W, seed=3)
    m = [c for c in fx.exact_correspondences(scene, stride=stride, noise_px=0.3, seed=4, both_orders=True)
         if pairs is None or {c.i, c.j} in pairs]
    Z = fx.perturb_depth(scene, smooth_rel=0.02, seed=5)
    return build_graph(scene, DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z)), m,
                       RefineConfig(pose_sigma=POSE_SIGMA))


def test_stage2_cost_is_similarity_invariant():
    """Stage II (reprojection) does not see a global similarity of depths + poses: the sub-pixel depth offsets
    are relative, so scaling depths and camera positions together changes no residual."""
    g, _ = _plane_graph(3, 72, 96, stride=2)
    V = g.vars
    assert np.abs(V.off_a).max() > 1e-4            # offsets are in play
    poses = [T.copy() for T in g.poses0]
    _, c0, _ = g.stage2(V.theta0, poses, jac=False)
    R = gtsam.Rot3.Expmap(np.array([0.1, -0.2, 0.05])).matrix()
    for s in (0.7, 1.3):
        moved = []
        for T in poses:
            T2 = np.eye(4)
            T2[:3, :3] = R @ T[:3, :3]
            T2[:3, 3] = s * (R @ T[:3, 3]) + np.array([0.3, -0.1, 0.2])
            moved.append(T2)
        _, c1, _ = g.stage2(V.theta0 * s, moved, jac=False)
        np.testing.assert_allclose(c1, c0, rtol=1e-9, atol=1e-9)


def test_schur_step_equals_full_system_step():
    """Eliminating the (diagonal) depth block onto the poses in closed form gives GTSAM's full elimination step."""
    g, _ = _plane_graph(3, 48, 64, stride=3)
    V = g.vars
    rng = np.random.default_rng(0)
    poses = [_perturb(T, rng, 0.01, 0.005) for T in g.poses0]
    terms, _, _ = fsolver._terms_and_costs(g, 2, V.theta0, poses, True)
    priors, _ = g.pose_priors(poses)
    lam = 1e-3
    n = V.n_vars
    layout = linear.KeyLayout(n, 1, len(poses), colamd=True)
    full = linear.damped(linear.accumulate(terms, layout), layout, np.full(n, lam), lam)
    dx_ref, dp_ref, _ = linear.solve(full, layout, priors)
    sch = linear.accumulate_pose_schur(terms, n, len(poses))
    np.testing.assert_allclose(sch.h, np.einsum("kii->ki", linear.accumulate(terms, layout).G_diag).ravel()[:n]
                               * (sch.h > 0), rtol=1e-10, atol=1e-12)
    dx, dp = linear.solve_pose_schur(sch, g.layout, np.full(n, lam), lam, priors)
    np.testing.assert_allclose(dp, dp_ref, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(dx, dx_ref, rtol=1e-6, atol=1e-9)


def _similarity(T: np.ndarray, omega, s: float, t) -> np.ndarray:
    R = gtsam.Rot3.Expmap(np.asarray(omega, float)).matrix()
    out = np.eye(4)
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = s * (R @ T[:3, 3]) + np.asarray(t, float)
    return out


def test_align_gauge_keeps_stage2_and_returns_each_group_to_its_priors():
    """Two view groups without a correspondence between them, each moved off the prior means by its own
    similarity: the alignment undoes both (each group has its own gauge) without touching Stage II."""
    g, stats = _plane_graph(4, 48, 64, stride=3, pairs=({0, 1}, {2, 3}))
    assert len(stats["view_groups"]) == 2 and sorted(map(sorted, g.view_groups())) == [[0, 1], [2, 3]]
    moves = {0: ([0.0, 0.01, -0.01], 1.02, [0.01, 0.0, 0.01]), 1: ([0.02, 0.0, 0.01], 0.97, [0.0, -0.02, 0.0])}
    group = {0: 0, 1: 0, 2: 1, 3: 1}
    poses = [_similarity(T, *moves[group[v]]) for v, T in enumerate(g.poses0)]
    theta = g.vars.theta0 * np.array([moves[group[int(v)]][1] for v in g.vars.view_of_var])
    _, c0, _ = g.stage2(theta, poses, jac=False)
    p0 = g.pose_priors(poses)[1]
    theta2, poses2, p2 = g.align_gauge(theta, poses, stage=2)
    _, c2, _ = g.stage2(theta2, poses2, jac=False)
    np.testing.assert_allclose(c2, c0, rtol=1e-8, atol=1e-8)
    assert p2 < 1e-6 * p0                       # back onto the prior means exactly
    for T, T0 in zip(poses2, g.poses0):
        np.testing.assert_allclose(T, T0, atol=1e-7)
    np.testing.assert_allclose(theta2, g.vars.theta0, rtol=1e-7)


def test_disconnected_groups_with_free_poses():
    """Each view group is anchored by its own pose priors; the refinement runs and improves every group."""
    scene = fx.make_plane_scene(4, H=72, W=96, seed=0)
    m = [c for c in fx.exact_correspondences(scene, stride=2, noise_px=0.2, seed=1, both_orders=True)
         if {c.i, c.j} in ({0, 1}, {2, 3})]
    Z = fx.perturb_depth(scene, smooth_rel=0.01, seed=2)
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    rng = np.random.default_rng(7)
    noisy = Scene("noisy", tuple(replace(v, T_world_cam=_perturb(v.T_world_cam, rng, *POSE_SIGMA)) for v in scene.views))
    r = refine_depths(noisy, dz, m, RefineConfig(pose_sigma=POSE_SIGMA))
    assert len(r.stats["view_groups"]) == 2

    def rel_rot_deg(Ts, a, b):                   # error of the relative rotation R_a^T R_b, degrees
        est = Ts[a][:3, :3].T @ Ts[b][:3, :3]
        ref = scene.views[a].T_world_cam[:3, :3].T @ scene.views[b].T_world_cam[:3, :3]
        return np.degrees(np.arccos(np.clip((np.trace(est @ ref.T) - 1) / 2, -1, 1)))
    # within each group the relative pose is what the data determines (the gauge is each group's own)
    for a, b in ((0, 1), (2, 3)):
        before = rel_rot_deg([v.T_world_cam for v in noisy.views], a, b)
        after = rel_rot_deg(r.T_world_cam_refined, a, b)
        assert after < min(before, 0.15), (a, b, before, after)   # measured ~0.09 deg
    st = r.stats
    assert st["after_stage2"]["reproj_median_px"] < 0.5 * st["before"]["reproj_median_px"]


def test_free_pose_covariances_are_exported(tmp_path):
    """With pose_sigma set, depth/<view>.npz carries a symmetric positive semi-definite 3x3 world covariance
    per refined pixel (depth and pose uncertainty together)."""
    from dataclasses import replace as _replace

    from mg_factor.demo import DemoConfig, run_demo, write_demo_outputs
    from mg_factor.io.outputs import read_depth_npz
    from mg_factor.refine import RefineConfig

    cfg = DemoConfig(seed=0, n_views=3)
    cfg = _replace(cfg, scene=_replace(cfg.scene, width=256, height=144),
                   pipeline=_replace(cfg.pipeline, refine=RefineConfig(pose_sigma=(0.01, 0.005))))
    res = run_demo(cfg)
    write_demo_outputs(res, tmp_path)
    d = read_depth_npz(sorted((tmp_path / "depth").glob("*.npz"))[0])
    C, pix = d["cov_world"], d["cov_pixel"]
    assert C.shape[1:] == (3, 3) and len(C) == len(pix) > 100
    assert np.allclose(C, np.transpose(C, (0, 2, 1)), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(C.astype(np.float64)) > -1e-12)  # positive semi-definite
