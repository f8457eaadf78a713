"""Two-stage refinement on tiny exact-geometry fixtures (planes seen by 3 cameras): accuracy vs ground
truth, Stage II vs Stage I, pose refinement, degenerate inputs."""
from __future__ import annotations

import numpy as np
import pytest

from mg_factor.errors import DegenerateError, InputError
from mg_factor.evaluation.metrics import depth_metrics, match_masks
from mg_factor.factors import fixtures as fx
from mg_factor.factors.variables import PixelVariables, build_observations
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
    assert st["after_stage1"]["reproj_median_px"] < st["before"]["reproj_median_px"]
    assert st["iterations"]["stage2"] == 0                                         # Stage II off by default
    assert st["n_variables"] > 1000
    # Stage II when asked for: it lowers the reprojection error it minimises and stops on convergence
    r2 = refine_depths(scene, dz, m, RefineConfig(n_2d=100))
    st2 = r2.stats
    assert st2["after_stage2"]["reproj_median_px"] < st2["after_stage1"]["reproj_median_px"]
    assert 0 < st2["iterations"]["stage2"] < 100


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


def test_deduplication_keeps_the_highest_confidence_of_each_code_like_lexsort():
    """``_best_of_each`` (stable sort by code, segment maximum) keeps what the first of each code in
    ``lexsort((-q, code))`` keeps: the highest Q, ties to the lowest index, NaN confidences included."""
    from mg_factor.factors.variables import _best_of_each
    rng = np.random.default_rng(0)
    for trial in range(300):
        n = int(rng.integers(0, 60))
        code, q = rng.integers(0, 8, n), rng.integers(0, 4, n).astype(float)
        if trial % 7 == 0 and n:
            q[rng.integers(0, n)] = np.nan
        idx = np.flatnonzero(rng.random(n) < 0.8)
        o = idx[np.lexsort((-q[idx], code[idx]))]
        ref = o[np.unique(code[o], return_index=True)[1]]
        assert np.array_equal(np.sort(_best_of_each(code, q, idx)), np.sort(ref))


def test_both_orders_are_deduplicated(case):
    scene, dz, m = case
    doubled = list(m) + [c.swapped() for c in m]
    r = refine_depths(scene, dz, doubled, RefineConfig())
    assert r.stats["dropped"]["duplicates"] >= sum(len(c) for c in m)


def _customfactor_graph(graph, stage: int):
    """The same objective as GTSAM CustomFactors (sub-pixel offsets folded into the endpoint rays)."""
    import gtsam

    from mg_factor.factors.consistency import Endpoint, make_stage1_factor, make_stage2_factors
    V, o = graph.vars, graph.obs
    nfg = gtsam.NonlinearFactorGraph()
    for k in range(len(o)):
        a = Endpoint(o.ray_a[k] * (1 + V.off_a[k]), T_world_cam=graph.poses0[o.view_a[k]])
        b = Endpoint(o.ray_b[k] * (1 + V.off_b[k]), T_world_cam=graph.poses0[o.view_b[k]])
        ka, kb = int(V.var_a[k]), int(V.var_b[k])
        if stage == 1:
            nfg.add(make_stage1_factor(ka, kb, a, b, float(o.q[k]), graph.delta_3d))
        else:
            for f in make_stage2_factors(ka, kb, a, b, graph.K[o.view_a[k]], graph.K[o.view_b[k]], o.uv_a[k],
                                         o.uv_b[k], float(o.q[k]), graph.delta_2d):
                nfg.add(f)
    return nfg


def _small_data_only_graph():
    """The data-only graph of a 3-view plane scene of 20 x 28 px with 8 % outlier matches (80-300 variables),
    small enough for GTSAM's optimizer over CustomFactors."""
    from mg_factor.refine import build_graph
    scene = fx.make_plane_scene(3, H=20, W=28, seed=7)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.003, seed=8)
    m = fx.exact_correspondences(scene, stride=4, noise_px=0.3, outlier_share=0.08, seed=9)
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    return build_graph(scene, dz, m, RefineConfig(log_depth_prior=False))[0]


@pytest.mark.parametrize("stage,with_prior", [(1, False), (2, False), (2, True)])
def test_lm_matches_gtsam_levenberg_marquardt_on_customfactors(stage, with_prior):
    """Our bulk LM and GTSAM's LevenbergMarquardtOptimizer over the CustomFactor versions reach the same
    optimum: relative cost within 1e-6, every depth within 0.1 mm (Huber outliers included; with and without
    the robust log-depth prior)."""
    import gtsam

    from mg_factor.factors import solver as fs
    from mg_factor.factors.prior import LogDepthPrior, make_log_depth_prior_factor
    graph = _small_data_only_graph()
    V = graph.vars
    assert 80 < V.n_vars < 300
    nfg = _customfactor_graph(graph, stage)
    if with_prior:
        sig = np.random.default_rng(3).uniform(0.002, 0.02, V.n_vars)
        graph = graph.with_depth_prior(LogDepthPrior(np.log(V.theta0), sig, 2.0))
        for k in range(V.n_vars):
            nfg.add(make_log_depth_prior_factor(k, V.theta0[k], sig[k], 2.0))
    settings = fs.LMSettings(max_iterations=500, rel_cost_tol=1e-13, rel_step_tol=1e-12)
    groups = V.component if stage == 1 else np.arange(V.n_vars)
    theta, _, rep = fs.levenberg_marquardt(graph, stage, V.theta0, graph.poses0, settings, groups)
    assert (rep.chord_steps > 0) == (not with_prior)       # the data-only graph's per-track chord steps
    vals = gtsam.Values()
    for k in range(V.n_vars):
        vals.insert(k, np.array([V.theta0[k]]))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(300)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(0.0)
    params.setlambdaUpperBound(1e12)
    res = gtsam.LevenbergMarquardtOptimizer(nfg, vals, params).optimize()
    ref = np.array([res.atVector(k)[0] for k in range(V.n_vars)])
    out = gtsam.Values()
    for k in range(V.n_vars):
        out.insert(k, np.array([theta[k]]))
    ours_cost, ref_cost = nfg.error(out), nfg.error(res)
    assert abs(rep.cost_final - ours_cost) <= 1e-9 * ours_cost          # our cost is the CustomFactors' cost
    assert abs(ours_cost - ref_cost) <= 1e-6 * ref_cost
    assert np.max(np.abs(theta - ref)) < 1e-4
    assert rep.cost_final < rep.cost_initial


def test_coupled_lm_with_chord_steps_matches_gtsam_levenberg_marquardt_on_customfactors():
    """The coupled graph (Stage I, the robust coupled log-depth prior, the field's smoothness and node priors),
    solved by our LM with chord steps (``LMSettings.chord_steps``: steps on the last factored system), reaches
    the optimum of GTSAM's LevenbergMarquardtOptimizer over the CustomFactor / GTSAM-factor versions: relative
    cost within 1e-6, every depth within 0.1 mm, every node within 1e-5 in log depth."""
    import gtsam

    from mg_factor.factors import solver as fs
    from mg_factor.factors.coupling import CorrectionGrid, CoupledLogDepthPrior, make_coupled_prior_factor
    graph = _small_data_only_graph()
    V, scene = graph.vars, graph.scene
    grid = CorrectionGrid(len(scene), scene.hw, 8.0, V.n_vars, smooth_sigma=0.005, node_sigma=0.2)
    idx, w = grid.weights(V.view_of_var, V.pix_of_var)
    sig = np.random.default_rng(3).uniform(0.002, 0.02, V.n_vars)
    coupled = graph.with_coupling(grid, CoupledLogDepthPrior(np.log(V.theta0), sig, 2.0, idx, w))
    n = V.n_vars + grid.n_nodes
    nfg = _customfactor_graph(graph, 1)
    for k in range(V.n_vars):
        nfg.add(make_coupled_prior_factor([k, *idx[k]], V.theta0[k], w[k], sig[k], 2.0))
    smooth = gtsam.noiseModel.Isotropic.Sigma(1, grid.smooth_sigma)
    for a, b in zip(grid.edge_a, grid.edge_b):
        nfg.add(gtsam.BetweenFactorVector(int(a), int(b), np.zeros(1), smooth))
    node = gtsam.noiseModel.Isotropic.Sigma(1, grid.node_sigma)
    for k in range(V.n_vars, n):
        nfg.add(gtsam.PriorFactorVector(k, np.zeros(1), node))
    theta0 = np.r_[V.theta0, np.zeros(grid.n_nodes)]
    settings = fs.LMSettings(max_iterations=200, rel_cost_tol=1e-12, rel_step_tol=1e-10)
    theta, _, rep = fs.levenberg_marquardt(coupled, 1, theta0, graph.poses0, settings, None)
    assert rep.chord_steps > 0
    vals = gtsam.Values()
    for k in range(n):
        vals.insert(k, theta0[k:k + 1].copy())
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(300)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(0.0)
    res = gtsam.LevenbergMarquardtOptimizer(nfg, vals, params).optimize()
    ref = np.array([res.atVector(k)[0] for k in range(n)])
    out = gtsam.Values()
    for k in range(n):
        out.insert(k, theta[k:k + 1].copy())
    ours_cost, ref_cost = nfg.error(out), nfg.error(res)
    assert abs(rep.cost_final - ours_cost) <= 1e-9 * ours_cost
    assert abs(ours_cost - ref_cost) <= 1e-6 * ref_cost
    assert np.max(np.abs(theta[:V.n_vars] - ref[:V.n_vars])) < 1e-4
    assert np.max(np.abs(theta[V.n_vars:] - ref[V.n_vars:])) < 1e-5
    # the same optimum without chord steps
    theta_full, _, rep_full = fs.levenberg_marquardt(coupled, 1, theta0, graph.poses0,
                                                     fs.LMSettings(200, 1e-12, 1e-10, chord_steps=False), None)
    assert rep_full.chord_steps == 0 and np.max(np.abs(theta_full - theta)) < 1e-7


def test_variable_without_information_is_a_degenerate_error():
    """A depth variable that no factor with non-zero weight sees is reported, never padded."""
    from mg_factor.factors import linear
    from mg_factor.factors.consistency import Linearized
    from mg_factor.factors.linear import KeyLayout, ResidualTerm
    lin = Linearized(np.ones((3, 1)), np.ones((3, 1, 1)))
    term = ResidualTerm(lin, np.array([1.0, 0.0, 1.0]), np.array([[0], [1], [2]]))
    with pytest.raises(DegenerateError, match="without information"):
        linear.accumulate([term], KeyLayout(3, 4), np.arange(3))
    sysm = linear.accumulate([term], KeyLayout(3, 4), np.array([0, 2]))   # slot 1 declared padding
    assert np.einsum("kii->ki", sysm.G_diag).ravel().tolist() == [1.0, 1.0, 1.0, 1.0]


def test_confidence_sigma_fit_recovers_the_generating_model():
    """Robust regression of log-depth residuals on confidence recovers sigma(C) = 0.01 C^-0.5 despite 5 %
    gross outliers, and a flat model where the confidence carries no information."""
    from mg_factor.factors.prior import fit_confidence_sigma
    rng = np.random.default_rng(0)
    C = rng.uniform(2.0, 20.0, 20000)
    r = rng.standard_normal(C.size) * 0.01 * C ** -0.5
    out = rng.random(C.size) < 0.05
    r[out] = rng.uniform(-0.2, 0.2, out.sum())
    m = fit_confidence_sigma(r, C)
    assert abs(m.b + 0.5) < 0.1
    for c in (3.0, 8.0, 15.0):
        assert abs(m.sigma(np.array([c]))[0] / (0.01 * c ** -0.5) - 1) < 0.15
    flat = fit_confidence_sigma(rng.standard_normal(C.size) * 0.004, C)
    assert abs(flat.b) < 0.05 and abs(flat.sigma(np.array([10.0]))[0] / 0.004 - 1) < 0.1


def test_prior_makes_the_estimate_depend_on_the_network_depth(case):
    """With the log-depth prior the refined depth depends on Z_tilde (a rescaled view moves the result,
    toward the rescaling), unlike the data-only graph, and the ground-truth error stays as low."""
    scene, dz, m = case
    masks = match_masks(m, len(scene), scene.hw)
    scaled = DepthMaps((dz.depth[0] * 1.03,) + tuple(dz.depth[1:]), dz.conf)
    out = {}
    for prior in (True, False):
        cfg = RefineConfig(log_depth_prior=prior, coupling="none")
        a = refine_depths(scene, dz, m, cfg)
        b = refine_depths(scene, scaled, m, cfg)
        ok = masks[0] & (a.depth_refined.depth[0] > 0)
        shift = np.median(np.log(b.depth_refined.depth[0][ok] / a.depth_refined.depth[0][ok]))
        out[prior] = (shift, depth_metrics(scene, a.depth_refined, m, masks)["abs_rel"],
                      depth_metrics(scene, dz, m, masks)["abs_rel"])
    assert out[True][0] > 2 * max(out[False][0], 1e-5)      # the prior carries Z_tilde's information
    assert out[True][0] < 0.5 * np.log(1.03)                 # ...but the matches still dominate
    assert out[True][1] <= 1.1 * out[False][1] and out[True][1] < 0.7 * out[True][2]


def test_correction_field_absorbs_a_view_scale_error(case):
    """With coupling within a view, a per-view rescaling of Z_tilde (smooth: the kind of error the field
    models) is taken up by that view's correction field: the field comes out at -log(1.03) on the
    rescaled view and ~0 on the others, the refined depth of the matched pixels barely moves (< 5 % of the
    rescaling), and the error against the truth stays as low as without the rescaling."""
    scene, dz, m = case
    masks = match_masks(m, len(scene), scene.hw)
    scaled = DepthMaps((dz.depth[0] * 1.03,) + tuple(dz.depth[1:]), dz.conf)
    cfg = RefineConfig()
    a = refine_depths(scene, dz, m, cfg)
    b = refine_depths(scene, scaled, m, cfg)
    assert a.field is not None and b.field is not None
    dc = [float(np.median(cb - ca)) for ca, cb in zip(a.field.correction, b.field.correction)]
    assert abs(dc[0] + np.log(1.03)) < 0.1 * np.log(1.03)
    assert all(abs(d) < 0.1 * np.log(1.03) for d in dc[1:])
    ok = masks[0] & (a.depth_refined.depth[0] > 0)
    shift = np.median(np.log(b.depth_refined.depth[0][ok] / a.depth_refined.depth[0][ok]))
    assert abs(shift) < 0.05 * np.log(1.03)
    ea = depth_metrics(scene, a.depth_refined, m, masks)["abs_rel"]
    eb = depth_metrics(scene, b.depth_refined, m, masks)["abs_rel"]
    assert eb <= 1.1 * ea


def test_redescending_kernels_on_gross_outliers():
    """20 % gross outliers: every 3D kernel lowers the matched-pixel error and reports the share of matches it
    treats as outliers (beyond delta_3d at the estimate), which recovers the injected 20 % (measured
    0.201-0.203); the redescending kernels, whose outlier influence vanishes, end well below Huber's
    constant-influence error (abs_rel measured: input 0.0096, Huber 0.0045, Cauchy 0.0022, Geman-McClure
    0.0016)."""
    scene = fx.make_plane_scene(3, H=96, W=128, seed=0)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.003, seed=1)
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    m = fx.exact_correspondences(scene, stride=2, noise_px=0.2, outlier_share=0.2, seed=3, both_orders=True)
    masks = match_masks(m, len(scene), scene.hw)
    before = depth_metrics(scene, dz, m, masks)["abs_rel"]
    err = {}
    for kernel in ("huber", "cauchy", "geman_mcclure"):
        r = refine_depths(scene, dz, m, RefineConfig(kernel_3d=kernel))
        assert r.stats["kernel_3d"] == kernel
        assert 0.17 < r.stats["outlier_share_3d"] < 0.23
        err[kernel] = depth_metrics(scene, r.depth_refined, m, masks)["abs_rel"]
    assert err["huber"] < 0.7 * before
    assert err["cauchy"] < 0.7 * err["huber"] and err["geman_mcclure"] < 0.7 * err["huber"]
    with pytest.raises(Exception, match="kernel_3d"):
        RefineConfig(kernel_3d="tukey")


def test_reused_stage1_jacobians_equal_a_fresh_linearisation():
    """With fixed poses the Stage I Jacobian is computed once per view pair and reused: on all rows, on a
    subset of rows and after the poses change, it equals stage1_linearize at the current values."""
    from mg_factor.factors.consistency import stage1_linearize
    from mg_factor.refine import build_graph
    scene = fx.make_plane_scene(3, H=20, W=28, seed=7)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.003, seed=8)
    m = fx.exact_correspondences(scene, stride=4, noise_px=0.3, outlier_share=0.08, seed=9)
    graph, _ = build_graph(scene, DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z)), m,
                           RefineConfig(log_depth_prior=False))
    V, o = graph.vars, graph.obs
    rng = np.random.default_rng(4)
    theta = V.theta0 * (1 + rng.normal(0, 0.01, V.n_vars))
    poses = [T.copy() for T in graph.poses0]

    def fresh(rows_idx, P):
        r, J = [], []
        for i, j, sl in o.pairs:
            ix = np.arange(sl.start, sl.stop)
            ix = ix[np.isin(ix, rows_idx)]
            za, dza, zb, dzb = graph._z(theta, ix, ix)
            lin = stage1_linearize(za, dza, o.ray_a[ix], P[i], zb, dzb, o.ray_b[ix], P[j])
            r.append(lin.r), J.append(lin.J_theta)
        return np.concatenate(r), np.concatenate(J)

    everything = np.arange(len(o))
    subset = np.sort(rng.choice(len(o), len(o) // 3, replace=False))
    mask = np.zeros(len(o), bool)
    mask[subset] = True
    c, s_ = np.cos(0.01), np.sin(0.01)
    turn = np.array([[c, -s_, 0, 0.002], [s_, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])   # the Jacobian rotates
    for P in (poses, [poses[0], poses[1] @ turn, poses[2]]):
        for rows, idx in ((None, everything), (mask, subset)):
            term, _, _ = graph.stage1(theta, P, rows=rows)
            r, J = fresh(idx, P)
            assert np.array_equal(term.lin.r, r) and np.allclose(term.lin.J_theta, J, rtol=1e-14, atol=0)
    derived = graph.with_depth_prior(None)
    assert derived._jac_cache is graph._jac_cache


def test_one_step_refit_pass_gives_the_converged_passes_result(case):
    """The coupled pass before the refit only feeds sigma(C_hat) its field: one LM iteration there
    (``refit_pass_iterations``, default 1) gives the same final depths as running that pass to convergence,
    to well below the error against the truth (measured on this fixture: the median change is 0.4 % of the
    median error; leaving the refit out, ``prior_refits=0``, changes it by 59 %)."""
    scene, dz, m = case
    masks = match_masks(m, len(scene), scene.hw)
    a = refine_depths(scene, dz, m, RefineConfig())
    b = refine_depths(scene, dz, m, RefineConfig(refit_pass_iterations=100))
    assert a.stats["iterations"]["stage1"] < b.stats["iterations"]["stage1"]
    ok = masks[0] & (a.depth_refined.depth[0] > 0)
    diff = np.abs(a.depth_refined.depth[0][ok] - b.depth_refined.depth[0][ok])
    err = np.abs(b.depth_refined.depth[0][ok] - scene.views[0].depth[ok])
    assert np.median(diff) < 0.02 * np.median(err)
    with pytest.raises(InputError, match="refit_pass_iterations"):
        RefineConfig(refit_pass_iterations=0)


def test_errors_and_stage2_cost_reused_from_an_earlier_evaluation(case):
    """refine._errors with an earlier evaluation recomputes only the rows of changed per-pixel variables and
    equals a full evaluation bit for bit; Stage II without iterations given that evaluation's cost reports the
    same cost as evaluating it itself (the coupled MAP graph of the default refinement)."""
    from mg_factor.factors import solver as fs
    from mg_factor.refine import _errors
    scene, dz, m = case
    r = refine_depths(scene, dz, m, RefineConfig())
    graph, poses = r.graph, list(r.T_world_cam_refined)
    V = graph.vars
    before = _errors(graph, r.theta, poses)
    theta = r.theta.copy()
    moved = np.random.default_rng(5).choice(V.n_vars, 40, replace=False)
    theta[moved] *= 1.003
    part, full = _errors(graph, theta, poses, before), _errors(graph, theta, poses)
    assert np.array_equal(part.e2, full.e2) and np.array_equal(part.e3, full.e3)
    assert np.array_equal(part.cost2, full.cost2) and not np.array_equal(part.e3, before.e3)
    nodes = theta.copy()
    nodes[V.n_vars] += 1e-3
    with pytest.raises(ValueError, match="only per-pixel variables"):
        _errors(graph, nodes, poses, before)
    settings = fs.LMSettings(0)
    a = fs.levenberg_marquardt(graph, 2, theta, poses, settings, np.arange(V.n_vars))[2]
    b = fs.levenberg_marquardt(graph, 2, theta, poses, settings, np.arange(V.n_vars), stage_cost=full.cost2)[2]
    assert a.cost_initial == b.cost_initial == b.cost_final and a.cost_initial > 0

def _neighbour_average_numpy(V, values, keep, R, sigma_px, edge_rel):
    """Reference: the NumPy gathers and bincounts the compiled loops replaced."""
    H, W = V.hw
    Hp, Wp = H + 2 * R, W + 2 * R
    values = np.asarray(values, np.float64).reshape(V.n_vars, -1)
    dy, dx = np.mgrid[-R:R + 1, -R:R + 1]
    disc = (dx * dx + dy * dy) <= (R + 0.5) ** 2
    dy, dx = dy[disc], dx[disc]
    off = dy * Wp + dx
    spatial = -(dx * dx + dy * dy) / (2.0 * sigma_px ** 2)
    out = []
    for v, Z in enumerate(V.init_depth):
        Lp = np.zeros((Hp, Wp), np.float32)
        Lp[R:R + H, R:R + W] = np.log(np.maximum(Z, 1e-12))
        Lp = Lp.reshape(-1)
        s = np.flatnonzero((V.view_of_var == v) & keep)
        px = V.pix_of_var[s]
        src = (px // W + R) * Wp + px % W + R
        t = src[:, None] + off[None, :]
        w = np.exp(spatial[None, :] - (Lp[t] - Lp[src][:, None]) ** 2 * (1.0 / (2.0 * edge_rel ** 2))).ravel()
        t = t.ravel()
        wsum = np.bincount(t, w, minlength=Hp * Wp)
        means = np.zeros((Hp * Wp, values.shape[1]))
        nz = wsum > 0
        for c in range(values.shape[1]):
            means[nz, c] = np.bincount(t, w * np.repeat(values[s, c], len(off)), minlength=Hp * Wp)[nz] / wsum[nz]
        crop = lambda a: a.reshape(Hp, Wp, *a.shape[1:])[R:R + H, R:R + W].reshape(H * W, *a.shape[1:])
        out.append((crop(wsum), crop(means), crop(np.bincount(t, w * w, minlength=Hp * Wp))))
    return out


def test_compiled_neighbour_average_equals_the_numpy_scatter(case):
    """Same weights and sums bit for bit (same float32 edge term, NumPy's exp, the same summation order), on
    depth maps with an edge (a 20 % step, whose weights underflow to 0) and two value columns."""
    from mg_factor.refine import neighbour_average
    scene, dz, m = case
    stepped = tuple(np.where(np.arange(z.shape[1])[None, :] < z.shape[1] // 2, z, 1.2 * z) for z in dz.depth)
    V = PixelVariables(scene, stepped, build_observations(scene, stepped, m)[0])
    rng = np.random.default_rng(5)
    values = rng.normal(size=(V.n_vars, 2))
    keep = rng.random(V.n_vars) < 0.8
    got = neighbour_average(V, values, keep, 4, 3.0, 0.01)
    ref = _neighbour_average_numpy(V, values, keep, 4, 3.0, 0.01)
    for g, r in zip(got, ref):
        for a, b in zip(g, r):
            assert np.array_equal(a, b)
    assert any(np.any((g[0] > 0) & (g[0] < 1e-3)) for g in got)      # the edge's tiny weights are in there


def test_closed_form_track_step_equals_the_block_system_step_and_holds_unseen_variables(monkeypatch):
    """Fixed poses, no field: the LM step of the pixel block in closed form (``node_schur.TrackSolver``: short
    tracks by their compiled inverses, longer ones by banded Cholesky, or one sparse LU when the banded work
    is over its limit) equals the generic block-system step (SciPy's solve of the same damped system), and a
    variable that no factor with non-zero weight sees is held (step 0, counted) in the data-only graph."""
    from mg_factor.factors import node_schur
    from mg_factor.factors import solver as fs
    from mg_factor.refine import build_graph
    scene = fx.make_plane_scene(3, H=20, W=28, seed=7)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.003, seed=8)
    m = fx.exact_correspondences(scene, stride=1, noise_px=0.3, outlier_share=0.08, seed=9)
    graph, _ = build_graph(scene, DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z)), m,
                           RefineConfig(log_depth_prior=False))
    V = graph.vars
    n = V.n_vars
    assert np.bincount(V.component).max() > 4 * node_schur.SMALL_BLOCK      # long tracks: the banded path
    for work, stage in ((node_schur.MAX_BANDED_WORK, 1), (0.0, 1), (node_schur.MAX_BANDED_WORK, 2)):
        monkeypatch.setattr(node_schur, "MAX_BANDED_WORK", work)
        terms, _, _ = fs._terms_and_costs(graph, stage, V.theta0, graph.poses0, True)
        t = terms[0]
        unseen = int(V.var_a[0])
        w = np.where((t.var == unseen).any(axis=1), 0.0, t.weight)
        terms = [fs.ResidualTerm(t.lin, w, t.var, t.pose)] + list(terms[1:])
        groups = V.component if stage == 1 else np.arange(n)
        lam = np.random.default_rng(stage).uniform(1e-4, 1e-1, int(groups.max()) + 1)
        act = np.ones(n, bool)
        rep_a, rep_b = fs.StageReport(), fs.StageReport()
        dx, _, fa = fs._block_step(graph, terms, act, graph.pack_components(), lam, groups, [], "gtsam", rep_a)
        ref, _, fb = fs._block_step(graph, terms, act, graph.pack_components(), lam, groups, [], "scipy", rep_b)
        assert np.abs(dx).max() > 1e-6
        np.testing.assert_allclose(dx, ref, rtol=1e-9, atol=1e-12)
        # the kept factors (chord steps): the step's own right-hand side gives the step again, and another one
        # the same step from both paths
        np.testing.assert_allclose(fa.solve(node_schur.gradient(terms, n, 0)[0]), dx, rtol=1e-9, atol=1e-12)
        g2 = np.random.default_rng(5).normal(size=n)
        np.testing.assert_allclose(fa.solve(g2), fb.solve(g2), rtol=1e-8, atol=1e-12)
        assert dx[unseen] == 0.0 and rep_a.held_without_information >= 1
        assert rep_a.held_without_information == rep_b.held_without_information
