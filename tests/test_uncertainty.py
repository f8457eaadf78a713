"""Marginal depth uncertainty: equals GTSAM's per-key Marginals, is calibrated on exact-geometry fixtures."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.stats import spearmanr

from mg_factor.factors import fixtures as fx
from mg_factor.factors import linear
from mg_factor.refine import RefineConfig, refine_depths
from mg_factor.types import DepthMaps, depth_to_world
from mg_factor.uncertainty import (UncertaintyConfig, _information_graph, _selected_inverse, depth_sigmas,
                                  marginal_posterior)


@pytest.fixture(scope="module")
def case():
    scene = fx.make_plane_scene(3, H=72, W=96, seed=0)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.002, seed=1)
    m = fx.exact_correspondences(scene, stride=2, noise_px=0.3, outlier_share=0.02, seed=2, both_orders=True)
    return scene, DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z)), m


@pytest.mark.parametrize("cfg", [RefineConfig(), RefineConfig(mode="superpixel", superpixel_method="grid", n_superpixels=30),
                                 RefineConfig(pose_sigma=(0.01, 0.01))])
def test_selected_inverse_equals_gtsam_marginals(case, cfg):
    scene, dz, m = case
    r = refine_depths(scene, dz, m, cfg)
    gfg, layout, slot, _, _ = _information_graph(r.graph, r.theta, list(r.T_world_cam_refined), 1e-12)
    bn = linear.eliminate(gfg, layout)
    diag, cov, _ = _selected_inverse(bn, layout)
    marg = gtsam.Marginals(gfg, bn.optimize())
    rng = np.random.default_rng(0)
    for k in rng.choice(layout.n_keys, 5, replace=False):
        ref = marg.marginalCovariance(int(k))
        assert np.allclose(diag[k], ref, rtol=1e-6, atol=1e-12 * np.abs(ref).max())
    if cfg.pose_sigma is not None:
        pk = layout.pose_key(1)
        assert np.allclose(cov[(pk, pk)], marg.marginalCovariance(pk), rtol=1e-6)


def test_sigmas_are_calibrated_on_fixture(case):
    scene, dz, m = case
    r = refine_depths(scene, dz, m, RefineConfig())
    u = depth_sigmas(r)
    e, s = [], []
    for v, view in enumerate(scene.views):
        ok = (u.sigma_ray[v] > 0) & (view.depth > 0)
        pe = depth_to_world(r.depth_refined.depth[v], view.K, view.T_world_cam)[ok]
        pg = depth_to_world(view.depth, view.K, view.T_world_cam)[ok]
        e.append(np.linalg.norm(pe - pg, axis=1)); s.append(u.sigma_ray[v][ok])
    e, s = np.concatenate(e), np.concatenate(s)
    coverage = np.mean(e <= 2 * s)
    assert 0.8 <= coverage <= 0.995, coverage
    assert spearmanr(s, e).correlation > 0.1
    assert 0.2 < u.variance_factor < 5.0          # 0.3 px noise at Q in [4, 10] -> s0^2 ~ 0.6
    assert u.cov_world is None


def test_free_pose_world_covariance(case):
    scene, dz, m = case
    r = refine_depths(scene, dz, m, RefineConfig(pose_sigma=(0.005, 0.005)))
    u = depth_sigmas(r)
    assert u.cov_world is not None and u.cov_world.shape[1:] == (3, 3)
    ev = np.linalg.eigvalsh(u.cov_world[:50])
    assert np.all(ev > -1e-12) and np.all(ev[:, -1] > 0)


@pytest.mark.parametrize("cfg", [RefineConfig(), RefineConfig(pose_sigma=(0.005, 0.005))])
def test_posterior_from_the_estimate_hook_gives_the_same_sigmas(case, cfg):
    """The pipeline's split: the marginals computed from ``on_estimate`` (the final estimate, before the dense
    maps exist), passed as they are or as the Future of another thread, give depth_sigmas bit for bit the
    sigmas it computes itself; a posterior of another estimate is refused."""
    from concurrent.futures import ThreadPoolExecutor
    scene, dz, m = case
    seen = []
    r = refine_depths(scene, dz, m, cfg, on_estimate=lambda g, th, P: seen.append(marginal_posterior(g, th, P)))
    assert len(seen) == 1 and seen[0].theta is r.theta
    a, b = depth_sigmas(r), depth_sigmas(r, posterior=seen[0])
    with ThreadPoolExecutor(max_workers=1) as pool:
        c = depth_sigmas(r, posterior=pool.submit(marginal_posterior, r.graph, r.theta, list(r.T_world_cam_refined)))
    for x, y, z in zip(a.sigma_depth + a.sigma_ray, b.sigma_depth + b.sigma_ray, c.sigma_depth + c.sigma_ray):
        assert np.array_equal(x, y) and np.array_equal(x, z) and np.any(x > 0)
    assert a.variance_factor == b.variance_factor and np.array_equal(a.var_theta, b.var_theta)
    if cfg.pose_sigma is not None:
        assert np.array_equal(a.cov_world, b.cov_world)
    other = marginal_posterior(r.graph, r.theta * 1.001, list(r.T_world_cam_refined))
    with pytest.raises(ValueError, match="another estimate"):
        depth_sigmas(r, posterior=other)


def test_patterns_built_ahead_by_the_refinement_give_the_same_systems(case):
    """The coupled graph's Stage I and Stage II sparsity patterns, built by the refinement beside its data-only
    pass and shared by the graphs derived from one graph, fit the terms at the final estimate, and the systems
    summed with them equal those summed with fresh patterns bit for bit."""
    from mg_factor.factors import node_schur
    from mg_factor.factors.solver import _terms_and_costs
    scene, dz, m = case
    r = refine_depths(scene, dz, m, RefineConfig())
    g, poses = r.graph, list(r.T_world_cam_refined)
    assert g.coupling is not None
    for stage in (1, 2):
        pat = g.coupled_pattern(stage, poses)
        assert g.coupled_pattern(stage, poses) is pat                  # built once
        terms, _, _ = _terms_and_costs(g, stage, r.theta, poses, True)
        assert pat.matches(terms)
        a = node_schur.accumulate(terms, g.vars.n_vars, g.coupling.n_nodes, pat)
        b = node_schur.accumulate(terms, g.vars.n_vars, g.coupling.n_nodes)
        for x, y in ((a.A, b.A), (a.B, b.B)):
            assert np.array_equal(x.indptr, y.indptr) and np.array_equal(x.indices, y.indices)
            assert np.array_equal(x.data, y.data)
        assert np.array_equal(a.C, b.C) and np.array_equal(a.g_d, b.g_d) and np.array_equal(a.g_c, b.g_c)


# --------------------------------------------------------------------------- noise model and calibration
@pytest.fixture(scope="module")
def strided():
    """A 4 px query grid (like the dense matcher) with 5 % gross outliers: reverted pixels, inflated variables
    and propagated pixels all occur."""
    scene = fx.make_plane_scene(3, H=72, W=96, seed=0)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.002, seed=1)
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    m = fx.exact_correspondences(scene, stride=4, noise_px=0.3, outlier_share=0.05, seed=2, both_orders=True)
    r = refine_depths(scene, dz, m, RefineConfig())
    return scene, dz, m, r, depth_sigmas(r)


def test_endpoint_noise_term_is_the_residual_jacobian_wrt_the_source_pixel(strided):
    """Sigma Q - I of a Stage II half equals A A^T with A = d r / d x_s, checked by central differences of the
    residual through the ray *and* the sub-pixel offset of factors.variables, in both directions of a pair
    (the compiled ``kernels.half_endpoint_noise``)."""
    from mg_factor.factors.consistency import rays, stage2_linearize
    from mg_factor.factors.variables import MAX_SUBPIXEL_OFFSET_REL
    from mg_factor.uncertainty import _depth_gradients, _half_noise

    scene, _, _, r, _ = strided
    g, V, o = r.graph, r.graph.vars, r.graph.obs
    poses = list(r.T_world_cam_refined)
    Sig = _half_noise(g, r.theta, poses, True)
    q2 = np.r_[o.q, o.q]
    assert np.allclose(_half_noise(g, r.theta, poses, False) * q2[:, None, None], np.eye(2))
    W = V.hw[1]
    M = len(o)
    i0, j0, sl = o.pairs[-1]
    for direction in (0, 1):                  # a -> b halves (rows k), then b -> a (rows M + k)
        i, j = (i0, j0) if direction == 0 else (j0, i0)
        uv_s, pix_s, var_s, uv_t = ((o.uv_a, o.pix_a, V.var_a, o.uv_b) if direction == 0 else
                                    (o.uv_b, o.pix_b, V.var_b, o.uv_a))
        grad = _depth_gradients(V.init_depth[i])
        checked = 0
        for k in np.arange(sl.start, sl.stop)[:40]:
            pix, var = int(pix_s[k]), int(var_s[k])
            z0 = float(V.init_depth[i].reshape(-1)[pix])

            def resid(uv):
                off = (grad[0][pix] * (uv[0] - pix % W) + grad[1][pix] * (uv[1] - pix // W)) / z0
                if abs(off) > MAX_SUBPIXEL_OFFSET_REL:
                    off = 0.0
                z = np.array([r.theta[var] * (1 + off)])
                lin, _ = stage2_linearize(z, np.ones(1), rays(uv[None], scene.views[i].K), poses[i],
                                          scene.views[j].K, poses[j], uv_t[k][None], jac=False)
                return lin.r[0]
            uv0 = uv_s[k].astype(float)
            off0 = (grad[0][pix] * (uv0[0] - pix % W) + grad[1][pix] * (uv0[1] - pix // W)) / z0
            if abs(off0) > 0.5 * MAX_SUBPIXEL_OFFSET_REL:      # keep clear of the offset cap
                continue
            h = 1e-4
            A = np.stack([(resid(uv0 + h * e) - resid(uv0 - h * e)) / (2 * h) for e in np.eye(2)], axis=1)
            hk = direction * M + k
            np.testing.assert_allclose(Sig[hk] * q2[hk] - np.eye(2), A @ A.T, rtol=1e-4, atol=1e-6)
            checked += 1
        assert checked >= 20


def test_endpoint_noise_of_superpixel_variables_is_the_ray_jacobian(case):
    """Log-scale (superpixel) variables take z0 at the rounded pixel, so the source endpoint moves the point
    only along its ray: Sigma Q - I = A A^T with A the central-difference derivative through the ray."""
    from mg_factor.factors.consistency import rays, stage2_linearize
    from mg_factor.uncertainty import _half_noise

    scene, dz, m = case
    r = refine_depths(scene, dz, m, RefineConfig(mode="superpixel", superpixel_method="grid", n_superpixels=30))
    g, V, o = r.graph, r.graph.vars, r.graph.obs
    assert V.log_scale
    poses = list(r.T_world_cam_refined)
    Sig = _half_noise(g, r.theta, poses, True)
    q2 = np.r_[o.q, o.q]
    i, j, sl = o.pairs[0]
    M = len(o)
    for direction in (0, 1):
        s_, t_ = (i, j) if direction == 0 else (j, i)
        uv_s, var_s, z0_s, uv_t = ((o.uv_a, V.var_a, V.z0_a, o.uv_b) if direction == 0 else
                                   (o.uv_b, V.var_b, V.z0_b, o.uv_a))
        for k in np.arange(sl.start, sl.stop)[:20]:
            z = V.depth(r.theta, var_s[k:k + 1], z0_s[k:k + 1])[0]

            def resid(uv):
                lin, _ = stage2_linearize(z, np.ones(1), rays(uv[None], scene.views[s_].K), poses[s_],
                                          scene.views[t_].K, poses[t_], uv_t[k][None], jac=False)
                return lin.r[0]
            uv0, h = uv_s[k].astype(float), 1e-4
            A = np.stack([(resid(uv0 + h * e) - resid(uv0 - h * e)) / (2 * h) for e in np.eye(2)], axis=1)
            hk = direction * M + k
            np.testing.assert_allclose(Sig[hk] * q2[hk] - np.eye(2), A @ A.T, rtol=1e-4, atol=1e-6)


def test_variance_factor_follows_the_true_match_noise():
    """s0^2 is estimated from the residuals: doubling the pixel noise of the matches quadruples it."""
    scene = fx.make_plane_scene(3, H=72, W=96, seed=0)
    Z = fx.perturb_depth(scene, smooth_rel=0.02, pixel_rel=0.002, seed=1)
    dz = DepthMaps(tuple(Z), tuple(np.ones_like(z) for z in Z))
    s0 = {}
    for noise in (0.3, 0.6):
        m = fx.exact_correspondences(scene, stride=2, noise_px=noise, outlier_share=0.02, seed=2, both_orders=True)
        s0[noise] = depth_sigmas(refine_depths(scene, dz, m, RefineConfig())).variance_factor
    assert 3.0 < s0[0.6] / s0[0.3] < 5.3, s0


def _errors(scene, depth, sigma, mask_fn):
    e, s = [], []
    for v, view in enumerate(scene.views):
        ok = mask_fn(v) & (sigma[v] > 0) & (view.depth > 0)
        pe = depth_to_world(depth[v], view.K, view.T_world_cam)[ok]
        pg = depth_to_world(view.depth, view.K, view.T_world_cam)[ok]
        e.append(np.linalg.norm(pe - pg, axis=1)); s.append(sigma[v][ok])
    return np.concatenate(e), np.concatenate(s)


def test_outlier_variables_carry_their_own_variance_factor(strided):
    """Variables failing the chi^2 test (gross outlier matches the Huber kernel only down-weights) are the
    ones with large errors; with their local factor their sigma still covers those errors."""
    scene, _, _, r, u = strided
    V = r.graph.vars
    zg = np.concatenate([scene.views[v].depth.reshape(-1)[V.pix_of_var[V.view_of_var == v]] for v in range(3)])
    order = np.concatenate([np.flatnonzero(V.view_of_var == v) for v in range(3)])
    err = np.empty(V.n_vars)
    err[order] = np.abs(r.theta[order] - zg)
    sd = np.sqrt(u.var_theta)
    ok = ~r.reverted
    inflated = ok & (u.local_factor > 1)
    assert 10 < inflated.sum() < 0.2 * ok.sum()
    assert np.median(err[inflated]) > 3 * np.median(err[ok & ~inflated])
    assert np.mean(err[inflated] <= 2 * sd[inflated]) > 0.8     # measured 0.84 (coupled graph), 0.86 (none)
    without = depth_sigmas(r, UncertaintyConfig(outlier_test_level=1.0))
    assert np.mean(err[inflated] <= 2 * np.sqrt(without.var_theta[inflated])) < 0.6


def test_reverted_and_propagated_pixels_get_honest_sigmas(strided):
    """Reverted pixels keep Z_tilde and get the sigma of an unrefined depth; pixels between the 4 px grid get
    the propagated correction (more accurate than Z_tilde) and a sigma that covers their error."""
    scene, dz, _, r, u = strided
    V = r.graph.vars
    assert r.reverted.sum() > 10 and r.propagation is not None
    rev = [np.zeros(scene.hw, bool) for _ in scene.views]
    for v in range(3):
        rev[v].reshape(-1)[V.pix_of_var[(V.view_of_var == v) & r.reverted]] = True
    e, s = _errors(scene, r.depth_refined.depth, u.sigma_ray, lambda v: rev[v])
    assert len(e) == r.reverted.sum() and np.all(s > 0) and np.mean(e <= 2 * s) > 0.85
    _, s_var = _errors(scene, r.depth_refined.depth, u.sigma_ray,
                       lambda v: np.isin(np.arange(scene.hw[0] * scene.hw[1]),
                                         V.pix_of_var[(V.view_of_var == v) & ~r.reverted]).reshape(scene.hw))
    # a depth the matches did not refine is less certain than a refined one (with coupling the reverted
    # pixel takes the field's prediction Z_tilde exp(c_v(p)): measured 1.8x, 2.6x without coupling)
    assert np.median(s) > 1.5 * np.median(s_var)
    prop = r.propagation.mask
    e_p, s_p = _errors(scene, r.depth_refined.depth, u.sigma_ray, lambda v: prop[v])
    e_0, _ = _errors(scene, dz.depth, u.sigma_ray, lambda v: prop[v])
    assert len(e_p) > 3 * V.n_vars                         # the 4 px grid now covers its cells
    assert np.median(e_p) < 0.5 * np.median(e_0)
    cov = np.mean(e_p <= 2 * s_p)
    # with coupling: field marginal + sigma(C_hat) x the leave-one-out gain of the residual interpolation
    assert 0.85 <= cov <= 0.995, cov
    assert spearmanr(s_p, e_p).correlation > 0


def test_config_validation():
    from mg_factor.errors import InputError
    with pytest.raises(InputError, match="outlier_test_level"):
        UncertaintyConfig(outlier_test_level=0.2)
    with pytest.raises(InputError, match="reverted_window_px"):
        UncertaintyConfig(reverted_window_px=0)


def _propagated_pixel_errors(flat_beyond_sources: bool = False):
    """weak_conf, 3 views, 256x144: (error, sigma, concentration) of the fused propagated pixels, and the largest
    concentration centre of the leave-one-out bins; ``flat_beyond_sources``: the scale held constant above it
    (the previous model) instead of extrapolated."""
    from dataclasses import replace

    import mg_factor.uncertainty as unc
    from mg_factor.demo import DemoConfig, run_demo
    fit, last = unc.predictive_scale, []

    def scale(*a, **k):
        ps, kf = fit(*a, **k)
        last.append(float(ps.centres[-1]))
        return (unc.PropagationScale(ps.centres, ps.k, 0.0) if flat_beyond_sources else ps), kf

    cfg = DemoConfig(family="weak_conf", n_views=3)
    try:
        unc.predictive_scale = scale
        res = run_demo(replace(cfg, scene=replace(cfg.scene, width=256, height=144)))
    finally:
        unc.predictive_scale = fit
    prop = res.refine_result.propagation
    e, s, c = [], [], []
    for k, v in enumerate(res.scene.views):
        m = np.asarray(prop.mask[k], bool) & np.asarray(res.fusion_masks[k], bool) & (v.depth > 0)
        pe = depth_to_world(res.depth_refined.depth[k], v.K, v.T_world_cam)[m]
        pg = depth_to_world(v.depth, v.K, v.T_world_cam)[m]
        e.append(np.linalg.norm(pe - pg, axis=1)); s.append(res.uncertainty.sigma_ray[k][m])
        c.append(np.asarray(prop.concentration[k])[m])
    return (*map(np.concatenate, (e, s, c)), last[0])


def test_propagated_pixels_are_covered_at_every_support_level():
    """Propagated pixels predicted from few sources (high concentration of the weights, the fringe of the
    matched region) err more; the leave-one-out scale binned by concentration covers every quartile. One
    scale for all (the previous model) covered 0.85 of the top quartile and 0.99 of the bottom one here."""
    e, s, c, _ = _propagated_pixel_errors()
    q = np.quantile(c, [0, 0.25, 0.5, 0.75, 1])
    cov = [np.mean(e[(c >= a) & (c <= b)] <= 2 * s[(c >= a) & (c <= b)]) for a, b in zip(q[:-1], q[1:])]
    assert min(cov) >= 0.9 and max(cov) <= 0.99, cov


def test_scale_beyond_the_held_out_sources_grows_like_a_weighted_means_variance():
    """A fifth of the propagated pixels here are predicted from fewer sources than any held-out source (their
    concentration is above the last bin's). Extrapolating k^2 linearly in c covers them better than holding
    k constant (measured: 0.933 -> 0.943 here; on weak_conf seed 4, 5 views, 0.845 -> 0.882, which lifted the
    fused cloud's coverage from 0.891 to 0.902), at the same errors."""
    e, s, c, last = _propagated_pixel_errors()
    e0, s0, c0, last0 = _propagated_pixel_errors(flat_beyond_sources=True)
    assert last == last0 and np.array_equal(e, e0)
    beyond = c > last
    assert 0.1 < beyond.mean() < 0.4
    assert np.all(s[beyond] >= s0[beyond]) and np.array_equal(s[~beyond], s0[~beyond])
    cov, cov0 = np.mean(e[beyond] <= 2 * s[beyond]), np.mean(e0[beyond] <= 2 * s0[beyond])
    assert cov >= cov0 + 0.005 and cov >= 0.93, (cov0, cov)
