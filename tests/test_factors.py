"""Stage I / II factors: analytic Jacobians vs gtsam.utils.numerical_derivative, Huber vs GTSAM's, and the
bulk (numpy -> GTSAM HessianFactor) path vs GTSAM's own linearisation of the CustomFactors."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import (numericalDerivative31, numericalDerivative32,
                                              numericalDerivative33, numericalDerivative41,
                                              numericalDerivative42, numericalDerivative43,
                                              numericalDerivative44)

from mg_factor.factors import linear
from mg_factor.factors.consistency import (Endpoint, make_stage1_factor, make_stage2_factors, rays,
                                           stage1_linearize, stage2_linearize)
from mg_factor.factors.linear import KeyLayout, ResidualTerm
from mg_factor.factors.robust import gtsam_huber_model, huber_loss, huber_weight

RNG = np.random.default_rng(0)
K = np.array([[300.0, 0.5, 160.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])


def _pose(rng, t_scale=0.3):
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.3, 3)), rng.normal(0, t_scale, 3))


def _cam_pair(rng):
    Ta = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.05, 3)), np.array([0.0, 0.0, 0.0]))
    Tb = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(0, 0.05, 3)), np.array([0.2, 0.01, 0.02]))
    return Ta, Tb


def test_huber_matches_gtsam():
    h = gtsam.noiseModel.mEstimator.Huber.Create(1.5)
    x = np.array([0.0, 0.3, 1.5, 2.0, 10.0])
    assert np.allclose(huber_weight(x, 1.5), [h.weight(v) for v in x])
    assert np.allclose(huber_loss(x, 1.5), [h.loss(v) for v in x])
    # the Q-weighted model: loss(||e||) == Q * rho_delta(||e||)
    for q, e in ((4.0, np.array([0.001, 0.002, -0.001])), (9.0, np.array([0.05, 0.0, 0.02]))):
        model = gtsam_huber_model(3, q, 0.01)
        assert model.loss(model.squaredMahalanobisDistance(e)) == pytest.approx(q * huber_loss(np.linalg.norm(e), 0.01))


def _values(za, zb, Ta=None, Tb=None):
    v = gtsam.Values()
    v.insert(0, np.array([za])); v.insert(1, np.array([zb]))
    if Ta is not None:
        v.insert(2, Ta); v.insert(3, Tb)
    return v


@pytest.mark.parametrize("log_scale", [False, True])
def test_stage1_jacobians_numerical(log_scale):
    Ta, Tb = _pose(RNG), _pose(RNG)
    a = Endpoint(rays(np.array([[100.0, 80.0]]), K)[0], 0.6, log_scale)
    b = Endpoint(rays(np.array([[200.0, 150.0]]), K)[0], 0.7, log_scale)
    f = make_stage1_factor(0, 1, a, b, 5.0, 0.01, pose_keys=(2, 3))
    th = (0.05, -0.02) if log_scale else (0.6, 0.7)

    def err(za, zb, A, B):
        return f.unwhitenedError(_values(np.ravel(za)[0], np.ravel(zb)[0], A, B))
    Hs = [np.zeros((3, 1), order="F"), np.zeros((3, 1), order="F"), np.zeros((3, 6), order="F"),
          np.zeros((3, 6), order="F")]
    from mg_factor.factors.consistency import stage1_error
    stage1_error(a, b, f, _values(th[0], th[1], Ta, Tb), Hs)
    num = [numericalDerivative41(err, th[0], th[1], Ta, Tb), numericalDerivative42(err, th[0], th[1], Ta, Tb),
           numericalDerivative43(err, th[0], th[1], Ta, Tb), numericalDerivative44(err, th[0], th[1], Ta, Tb)]
    for H, N in zip(Hs, num):
        assert np.allclose(H, N, atol=1e-6), (H, N)


@pytest.mark.parametrize("log_scale", [False, True])
def test_stage2_jacobians_numerical(log_scale):
    Ta, Tb = _cam_pair(RNG)
    a = Endpoint(rays(np.array([[150.0, 100.0]]), K)[0], 0.6, log_scale)
    b = Endpoint(rays(np.array([[120.0, 110.0]]), K)[0], 0.6, log_scale)
    f_ab, _ = make_stage2_factors(0, 1, a, b, K, K, np.array([150.0, 100.0]), np.array([120.0, 110.0]), 4.0, 3.0,
                                  pose_keys=(2, 3))
    th = 0.03 if log_scale else 0.6

    def err(z, A, B):
        v = gtsam.Values(); v.insert(0, np.array([np.ravel(z)[0]])); v.insert(2, A); v.insert(3, B)
        return f_ab.unwhitenedError(v)
    from mg_factor.factors.consistency import stage2_error
    Hs = [np.zeros((2, 1), order="F"), np.zeros((2, 6), order="F"), np.zeros((2, 6), order="F")]
    v = gtsam.Values(); v.insert(0, np.array([th])); v.insert(2, Ta); v.insert(3, Tb)
    stage2_error(a, K, np.array([120.0, 110.0]), None, f_ab, v, Hs)
    num = [numericalDerivative31(err, th, Ta, Tb), numericalDerivative32(err, th, Ta, Tb),
           numericalDerivative33(err, th, Ta, Tb)]
    for H, N in zip(Hs, num):
        assert np.allclose(H, N, atol=1e-4 * max(1, np.abs(N).max())), (H, N)


def test_bulk_matches_customfactor_residuals_and_jacobians():
    Ta, Tb = _cam_pair(RNG)
    uva = RNG.uniform([50, 50], [250, 200], (5, 2)); uvb = RNG.uniform([50, 50], [250, 200], (5, 2))
    za, zb = RNG.uniform(0.4, 0.8, 5), RNG.uniform(0.4, 0.8, 5)
    da, db = rays(uva, K), rays(uvb, K)
    lin1 = stage1_linearize(za, np.ones(5), da, Ta.matrix(), zb, np.ones(5), db, Tb.matrix(), with_pose=True)
    lin2, _ = stage2_linearize(za, np.ones(5), da, Ta.matrix(), K, Tb.matrix(), uvb, with_pose=True)
    for k in range(5):
        a, b = Endpoint(da[k]), Endpoint(db[k])
        f1 = make_stage1_factor(0, 1, a, b, 1.0, 1.0, (2, 3))
        f2 = make_stage2_factors(0, 1, a, b, K, K, uva[k], uvb[k], 1.0, 1e6, (2, 3))[0]
        vals = _values(za[k], zb[k], Ta, Tb)
        assert np.allclose(f1.unwhitenedError(vals), lin1.r[k])
        assert np.allclose(f2.unwhitenedError(vals), lin2.r[k])
        jf = f2.linearize(vals)          # q = 1 and Huber inactive: whitened A == J
        A = jf.jacobian()[0]
        assert np.allclose(A[:, 0], lin2.J_theta[k, :, 0], rtol=1e-6, atol=1e-8)
        assert np.allclose(A[:, 1:7], lin2.J_pose[k, :, 0], rtol=1e-6, atol=1e-6)
        assert np.allclose(A[:, 7:13], lin2.J_pose[k, :, 1], rtol=1e-6, atol=1e-6)


def test_bulk_gaussian_graph_equals_gtsam_linearisation():
    """The HessianFactor system built in bulk solves to the same step as GTSAM's linearised CustomFactors."""
    Ta, Tb = _cam_pair(RNG)
    n = 6
    uva = RNG.uniform([50, 50], [250, 200], (n, 2)); uvb = RNG.uniform([50, 50], [250, 200], (n, 2))
    za, zb = RNG.uniform(0.4, 0.8, n), RNG.uniform(0.4, 0.8, n)
    q = RNG.uniform(3, 9, n)
    da, db = rays(uva, K), rays(uvb, K)
    # chain: variable k (view a) and n + k (view b); pair k also couples a_k with b_{k+1}
    lin = stage1_linearize(za, np.ones(n), da, Ta.matrix(), zb, np.ones(n), db, Tb.matrix())
    e = np.linalg.norm(lin.r, axis=1)
    w = q * huber_weight(e, 0.05)
    var = np.stack([np.arange(n), n + np.arange(n)], 1)
    layout = KeyLayout(2 * n, 1, 0, colamd=True)
    system = linear.accumulate([ResidualTerm(lin, w, var)], layout)
    dx, _, _ = linear.solve(system, layout)
    nfg = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    for k in range(n):
        nfg.add(make_stage1_factor(k, n + k, Endpoint(da[k], T_world_cam=Ta.matrix()),
                                   Endpoint(db[k], T_world_cam=Tb.matrix()), q[k], 0.05))
        vals.insert(k, np.array([za[k]])); vals.insert(n + k, np.array([zb[k]]))
    # anchor with weak priors so both systems are non-singular in the same way
    gfg = nfg.linearize(vals)
    ref = gfg.optimize()
    ref_dx = np.array([ref.at(k)[0] for k in range(2 * n)])
    assert np.allclose(dx, ref_dx, rtol=1e-6, atol=1e-9)
    # without active Huber the bulk constant term is twice GTSAM's graph error
    quad = linear.accumulate([ResidualTerm(lin, q, var)], layout)
    nfg2 = gtsam.NonlinearFactorGraph()
    for k in range(n):
        nfg2.add(make_stage1_factor(k, n + k, Endpoint(da[k], T_world_cam=Ta.matrix()),
                                    Endpoint(db[k], T_world_cam=Tb.matrix()), q[k], 1e6))
    assert quad.f == pytest.approx(2 * nfg2.error(vals), rel=1e-6)
    # the scipy reference solves the same system
    dxs, _ = linear.solve_scipy(system, layout)
    assert np.allclose(dxs, dx, atol=1e-9)


def test_pack_keeps_components_whole():
    comp = np.repeat(np.arange(7), [1, 3, 3, 5, 2, 20, 1])
    slot, n_slots = linear.pack(comp, 8)
    assert len(np.unique(slot)) == len(comp) and n_slots % 8 == 0
    for c in range(7):
        keys = np.unique(slot[comp == c] // 8)
        size = np.sum(comp == c)
        assert len(keys) == (1 if size <= 8 else -(-size // 8))


@pytest.mark.parametrize("name, make", [("cauchy", gtsam.noiseModel.mEstimator.Cauchy.Create),
                                        ("geman_mcclure", gtsam.noiseModel.mEstimator.GemanMcClure.Create)])
def test_redescending_kernels_match_gtsam(name, make):
    from mg_factor.factors.robust import KERNELS

    loss, weight = KERNELS[name]
    k = 0.7
    m = make(k)
    x = np.array([0.0, 0.1, 0.69, 0.71, 2.0, 30.0])
    assert np.allclose(loss(x, k), [m.loss(v) for v in x])
    assert np.allclose(weight(x, k), [m.weight(v) for v in x])
    # IRLS weight = rho'(x) / x, checked against a central difference of the loss
    h = 1e-6
    xs = x[1:]
    assert np.allclose((loss(xs + h, k) - loss(xs - h, k)) / (2 * h) / xs, weight(xs, k), rtol=1e-5)
