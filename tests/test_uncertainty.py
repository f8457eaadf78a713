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
from mg_factor.uncertainty import _information_graph, _selected_inverse, depth_sigmas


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
