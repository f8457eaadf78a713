"""Coupling within a view (factors/coupling.py) and the closed-form depth elimination onto the field nodes
(factors/node_schur.py): bilinear field, the coupled prior against its CustomFactor and numerical
derivatives, and the reduced solve / marginals against a dense solve of the full system."""
from __future__ import annotations

import gtsam
import pytest
import numpy as np
import scipy.sparse as sp

from mg_factor.errors import DegenerateError
from mg_factor.factors import node_schur
from mg_factor.factors.consistency import Linearized
from mg_factor.factors.coupling import (CorrectionGrid, CoupledLogDepthPrior, GridShape, bilinear,
                                        coupled_prior_error, make_coupled_prior_factor)
from mg_factor.factors.linear import ResidualTerm
from mg_factor.factors.robust import huber_loss

RNG = np.random.default_rng(3)


def test_bilinear_field_reproduces_a_linear_field_exactly():
    sh = GridShape(90, 130, 32.0)
    assert sh.nx == 6 and sh.ny == 4                       # nodes at 0, 32, ..., 160 >= 129
    gy, gx = np.divmod(np.arange(sh.n), sh.nx)
    nodes = 0.01 + 1e-4 * gx * 32 - 2e-4 * gy * 32          # c = a + b u + d v at the nodes
    u, v = RNG.uniform(0, 129, 500), RNG.uniform(0, 89, 500)
    idx, w = bilinear(sh, u, v)
    assert np.allclose(w.sum(1), 1) and np.all(w >= 0)
    assert np.allclose((nodes[idx] * w).sum(1), 0.01 + 1e-4 * u - 2e-4 * v, atol=1e-12)


def test_grid_terms_are_the_stated_noise_models():
    g = CorrectionGrid(2, (64, 96), 32.0, offset=5, smooth_sigma=0.005, node_sigma=0.2)
    theta = np.r_[np.ones(5), RNG.normal(0, 0.01, g.n_nodes)]
    (smooth, node), cost, owner = g.terms(theta, scale=2.0)
    n_edges = 2 * ((g.shape.nx - 1) * g.shape.ny + g.shape.nx * (g.shape.ny - 1))
    assert len(smooth.weight) == n_edges and len(node.weight) == g.n_nodes
    a, b = smooth.var[:, 0], smooth.var[:, 1]
    assert np.allclose(smooth.lin.r[:, 0], (theta[a] - theta[b]) / 0.005)
    assert np.allclose(cost, 2.0 * 0.5 * np.r_[((theta[a] - theta[b]) / 0.005) ** 2, (theta[5:] / 0.2) ** 2])
    assert set(np.unique(owner)) <= set(range(5, 5 + g.n_nodes))
    # no edge crosses from one view's grid into the other's
    assert np.all((a - 5) // g.shape.n == (b - 5) // g.shape.n)


def test_coupled_prior_matches_its_custom_factor_and_numerical_derivatives():
    n = 6
    z0 = RNG.uniform(0.4, 0.9, n)
    node_idx = n + RNG.integers(0, 10, (n, 4))
    node_w = RNG.dirichlet(np.ones(4), n)
    sig = RNG.uniform(0.002, 0.02, n)
    prior = CoupledLogDepthPrior(np.log(z0), sig, 2.0, node_idx, node_w)
    theta = np.r_[z0 * np.exp(RNG.normal(0, 0.03, n)), RNG.normal(0, 0.01, 10)]
    term, cost = prior.term(theta)
    for i in range(n):
        keys = [i, *node_idx[i]]
        vals = gtsam.Values()
        for k in range(n + 10):
            vals.insert(k, np.array([theta[k]]))
        f = make_coupled_prior_factor(keys, z0[i], node_w[i], sig[i], 2.0)
        assert np.isclose(f.error(vals), cost[i], rtol=1e-9)
        # analytic Jacobians of the error function vs central differences
        H = [np.zeros((1, 1)) for _ in range(5)]
        coupled_prior_error(float(np.log(z0[i])), node_w[i], f, vals, H)
        for c, k in enumerate(keys):
            d = np.zeros(n + 10)
            d[k] = 1e-6
            vp, vm = gtsam.Values(), gtsam.Values()
            for q in range(n + 10):
                vp.insert(q, np.array([theta[q] + d[q]])); vm.insert(q, np.array([theta[q] - d[q]]))
            num = (coupled_prior_error(float(np.log(z0[i])), node_w[i], f, vp, None)
                   - coupled_prior_error(float(np.log(z0[i])), node_w[i], f, vm, None)) / 2e-6
            if np.count_nonzero(np.array(keys) == k) == 1:      # repeated node keys sum their columns
                assert np.isclose(H[c][0, 0], num[0], rtol=1e-5, atol=1e-6)
                assert np.isclose(term.lin.J_theta[i, 0, c] * sig[i], H[c][0, 0], rtol=1e-9)
    assert np.allclose(huber_loss(np.abs(term.lin.r[:, 0]), 2.0), cost)


def _random_coupled_system(n_small=40, big=80, n_nodes=12):
    """Block-diagonal pixel block (blocks of 1-4 variables, and one of ``big`` variables, over the dense
    limit), random couplings to the nodes; SPD overall."""
    sizes = list(RNG.integers(1, 5, n_small)) + [big]
    comp = np.repeat(np.arange(len(sizes)), sizes)
    n = len(comp)
    H = np.zeros((n + n_nodes, n + n_nodes))
    s0 = 0
    for s in sizes:
        M = RNG.normal(size=(s + 2, s))
        if s == big:                                           # a sparse chain, like a long track
            M = np.zeros((2 * s, s))
            M[np.arange(s), np.arange(s)] = 1.0
            M[s + np.arange(s - 1), np.arange(s - 1)] = 1.0
            M[s + np.arange(s - 1), np.arange(1, s)] = -1.0
        H[s0:s0 + s, s0:s0 + s] = M.T @ M + 0.1 * np.eye(s)
        s0 += s
    Bm = np.zeros((n, n_nodes))
    for i in range(n):
        Bm[i, RNG.choice(n_nodes, 2, replace=False)] = RNG.normal(0, 0.3, 2)
    H[:n, n:], H[n:, :n] = Bm, Bm.T
    C = RNG.normal(size=(n_nodes + 3, n_nodes))
    H[n:, n:] = C.T @ C + Bm.T @ Bm + np.eye(n_nodes)
    g = RNG.normal(size=n + n_nodes)
    sysm = node_schur.CoupledSystem(sp.csr_matrix(H[:n, :n]), sp.csr_matrix(Bm), H[n:, n:].copy(), g[:n], g[n:], 0.0)
    return sysm, comp, H, g


def test_node_schur_step_equals_the_dense_solve():
    sysm, comp, H, g = _random_coupled_system()
    assert any(s > node_schur.MAX_DENSE_COMPONENT for s in np.bincount(comp))   # the sparse-LU path runs
    n = len(comp)
    dd, dc = node_schur.solve(sysm, comp, np.zeros(n), 0.0, dim=5, min_diag=0.0)
    x = np.linalg.solve(H, g)
    assert np.allclose(np.r_[dd, dc], x, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("solver", ["gtsam", "scipy"])
def test_kept_step_factors_solve_the_same_system_for_a_new_right_hand_side(solver):
    """``solve`` keeps the damped system's factors (``PatternCache.last_step``); a solve with them for another
    right-hand side (a chord step) equals the dense solve of the damped matrix, and ``gradient`` is
    ``accumulate``'s right-hand side."""
    sysm, comp, H, g = _random_coupled_system()
    n = len(comp)
    lam = np.full(n, 0.3)
    cache = node_schur.PatternCache()
    node_schur.solve(sysm, comp, lam, 0.1, dim=5, min_diag=0.0, cache=cache, solver=solver)
    Hd = H.copy()
    Hd[np.diag_indices_from(Hd)] *= 1.0 + np.r_[lam, np.full(len(H) - n, 0.1)]
    g2 = RNG.normal(size=len(H))
    dd, dc = cache.last_step.solve(g2[:n], g2[n:])
    assert np.allclose(np.r_[dd, dc], np.linalg.solve(Hd, g2), rtol=1e-8, atol=1e-10)
    terms = [ResidualTerm(Linearized(RNG.normal(size=(30, 2)), RNG.normal(size=(30, 2, 3))), RNG.uniform(0, 2, 30),
                          RNG.integers(-1, n + 12, (30, 3)))]
    full = node_schur.accumulate(terms, n, 12)
    g_d, g_c = node_schur.gradient(terms, n, 12)
    assert np.array_equal(g_d, full.g_d) and np.array_equal(g_c, full.g_c)


def test_compiled_schur_complement_equals_scipys_products_and_the_dense_one():
    sysm, comp, H, g = _random_coupled_system()
    n = len(comp)
    blk = node_schur.PixelBlock(sysm.A, comp)
    S_kernel, X = node_schur._reduced(sysm, blk, sysm.C, with_X=False)
    S_scipy, X2 = node_schur._reduced(sysm, blk, sysm.C, with_X=True)
    assert X is None and X2 is not None
    np.testing.assert_allclose(S_kernel, S_scipy, rtol=1e-13, atol=1e-13)
    # and the Schur complement itself (the large block through its LU in both)
    S_dense = H[n:, n:] - H[n:, :n] @ np.linalg.solve(H[:n, :n], H[:n, n:])
    np.testing.assert_allclose(S_kernel, S_dense, rtol=1e-9, atol=1e-10)


def test_banded_pixel_block_equals_the_dense_solve_and_schur_complement(monkeypatch):
    """Banded mode (the coupled steps): tracks above SMALL_BLOCK by banded Cholesky (here a dense 12 x 12 and
    30 x 30 block, bandwidth s - 1, and the 80-variable chain), the rest by the compiled inverses: the step and
    the Schur complement equal the dense ones; with too much banded work it falls back to the explicit
    inverses with the same results."""
    sysm, comp, _, _ = _random_coupled_system(n_small=30)
    n = len(comp)
    assert np.bincount(comp).max() > node_schur.MAX_DENSE_COMPONENT
    extra = []
    for s_ in (12, 30):                                       # two mid-size dense tracks appended
        M = RNG.normal(size=(s_ + 3, s_))
        extra.append(M.T @ M + 0.1 * np.eye(s_))
    A2 = sp.block_diag([sysm.A] + extra, format="csr")
    comp2 = np.r_[comp, np.repeat([comp.max() + 1, comp.max() + 2], [12, 30])]
    m = A2.shape[0] - n
    k = sysm.B.shape[1]
    B_new = RNG.normal(0, 0.3, (m, k)) * (RNG.random((m, k)) < 0.3)
    B2 = sp.vstack([sysm.B, sp.csr_matrix(B_new)]).tocsr()
    C2 = sysm.C + B2[n:].T @ B2[n:] + np.eye(len(sysm.C))
    sys2 = node_schur.CoupledSystem(A2, B2, C2, RNG.normal(size=A2.shape[0]), sysm.g_c, 0.0)
    Ad = A2.toarray()
    S_dense = C2 - B2.T.toarray() @ np.linalg.solve(Ad, B2.toarray())
    b = RNG.normal(size=A2.shape[0])
    for work in (node_schur.MAX_BANDED_WORK, 0.0):
        monkeypatch.setattr(node_schur, "MAX_BANDED_WORK", work)
        blk = node_schur.PixelBlock(A2, comp2, banded=True)
        assert (blk.banded is not None) == (work > 0)
        S, _ = node_schur._reduced(sys2, blk, C2, with_X=False)
        np.testing.assert_allclose(S, S_dense, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(blk.solve(b), np.linalg.solve(Ad, b), rtol=1e-9, atol=1e-12)


def test_banded_block_names_a_variable_of_a_track_that_is_not_positive_definite():
    import re
    sysm, comp, _, _ = _random_coupled_system()
    A = sysm.A.tolil()
    big = np.flatnonzero(np.bincount(comp) > node_schur.SMALL_BLOCK)[0]
    rows = np.flatnonzero(comp == big)
    A[rows[3], rows[3]] = -1.0
    with pytest.raises(DegenerateError, match="singular") as err:
        node_schur.PixelBlock(A.tocsr(), comp, banded=True)
    assert int(re.search(r"variable (\d+)", str(err.value)).group(1)) in rows


def test_node_schur_marginals_equal_the_dense_inverse():
    sysm, comp, H, _ = _random_coupled_system()
    n = len(comp)
    Hi = np.linalg.inv(H)
    assert any(s > node_schur.MAX_DENSE_COMPONENT for s in np.bincount(comp))   # diag(A^-1) from the LU too
    var_d, Sig = node_schur.marginals(sysm, comp, dim=5, min_diag=0.0)
    assert np.allclose(var_d, np.diag(Hi)[:n], rtol=1e-8)
    assert np.allclose(Sig, Hi[n:, n:], rtol=1e-8, atol=1e-12)


def test_node_schur_marginals_of_a_diagonal_pixel_block_ignore_the_track_components(monkeypatch):
    """Stage II's halves and the prior are unary in the depths, so the marginals' pixel block is diagonal; each
    variable is then its own block whatever the track labels say (no sparse LU of a long track: at 9 views
    that took the uncertainty from 1.7 to 2.6 s): the same variances as the dense inverse, and bit for bit
    those of labels that are one block per variable."""
    def no_lu(*a, **k):
        raise AssertionError("a diagonal pixel block needs no sparse LU")
    monkeypatch.setattr(node_schur.spla, "splu", no_lu)
    sysm, comp, H, _ = _random_coupled_system()
    n = len(comp)
    H[:n, :n] = np.diag(np.diag(H[:n, :n]))
    H[n:, n:] += sysm.B.T @ sysm.B        # keep H positive definite with the weaker pixel block
    sysd = node_schur.CoupledSystem(sp.csr_matrix(np.diag(np.diag(H[:n, :n]))), sysm.B, H[n:, n:].copy(),
                                    sysm.g_d, sysm.g_c, 0.0)
    assert any(s > node_schur.MAX_DENSE_COMPONENT for s in np.bincount(comp))
    var_d, Sig = node_schur.marginals(sysd, comp, dim=5, min_diag=0.0)
    Hi = np.linalg.inv(H)
    assert np.allclose(var_d, np.diag(Hi)[:n], rtol=1e-8) and np.allclose(Sig, Hi[n:, n:], rtol=1e-8, atol=1e-12)
    var_1, Sig_1 = node_schur.marginals(sysd, np.arange(n), dim=5, min_diag=0.0)
    assert np.array_equal(var_d, var_1) and np.array_equal(Sig, Sig_1)


def test_diagonal_block_inverts_bit_for_bit_like_one_variable_blocks_and_names_a_zero():
    d = np.abs(RNG.normal(size=500)) + 1e-3
    A = sp.csr_matrix(sp.diags(d))
    fast, general = node_schur.DiagonalBlock(A.data), node_schur.PixelBlock(A, np.arange(len(d)))
    assert np.array_equal(fast.small_inv.toarray(), general.small_inv.toarray())
    assert np.array_equal(fast.inverse_diagonal(), general.inverse_diagonal())
    b = RNG.normal(size=len(d))
    assert np.array_equal(fast.solve(b), general.solve(b))
    d[17] = 0.0
    with pytest.raises(DegenerateError, match="variable 17"):
        node_schur.DiagonalBlock(d)


def test_node_schur_accumulate_matches_dense_normal_equations():
    n_pix, n_nodes = 7, 4
    r = RNG.normal(size=(5, 1))
    J = RNG.normal(size=(5, 1, 3))
    var = np.array([[0, 7, 8], [1, 8, 9], [2, 9, 10], [3, 7, 10], [6, 8, 7]])
    w = RNG.uniform(0.5, 2, 5)
    sysm = node_schur.accumulate([ResidualTerm(Linearized(r, J), w, var)], n_pix, n_nodes)
    Jd = np.zeros((5, n_pix + n_nodes))
    for k in range(5):
        for c in range(3):
            Jd[k, var[k, c]] += J[k, 0, c]
    Hd = Jd.T @ (w[:, None] * Jd)
    gd = -Jd.T @ (w * r[:, 0])
    assert np.allclose(sysm.A.toarray(), Hd[:n_pix, :n_pix]) and np.allclose(sysm.B.toarray(), Hd[:n_pix, n_pix:])
    assert np.allclose(sysm.C, Hd[n_pix:, n_pix:]) and np.allclose(np.r_[sysm.g_d, sysm.g_c], gd)


def test_node_schur_accumulate_sums_multi_row_terms_and_missing_variables():
    """Terms of 3-row residuals over two variables (Stage I's shape) with missing entries (-1), 1-row terms
    over a pixel and three nodes (the prior's shape) and node-only terms sum to the dense normal equations."""
    n_pix, n_nodes = 6, 4
    specs = [(3, np.array([[0, 1], [1, 2], [2, -1], [4, 5], [5, 0], [-1, 3]])),
             (1, np.array([[0, 6, 7, 8], [3, 7, 8, 9], [5, 9, 6, 7], [1, -1, 8, 9]])),
             (1, np.array([[6, 7], [8, 9], [9, 6]]))]
    terms, Jd_rows, w_rows, r_rows = [], [], [], []
    for m, var in specs:
        k, nt = var.shape
        r, J, w = RNG.normal(size=(k, m)), RNG.normal(size=(k, m, nt)), RNG.uniform(0.5, 2, k)
        terms.append(ResidualTerm(Linearized(r, J), w, var))
        for i in range(k):
            for row in range(m):
                jd = np.zeros(n_pix + n_nodes)
                for c in range(nt):
                    if var[i, c] >= 0:
                        jd[var[i, c]] += J[i, row, c]
                Jd_rows.append(jd); w_rows.append(w[i]); r_rows.append(r[i, row])
    Jd, wd, rd = np.array(Jd_rows), np.array(w_rows), np.array(r_rows)
    Hd, gd = Jd.T @ (wd[:, None] * Jd), -Jd.T @ (wd * rd)
    sysm = node_schur.accumulate(terms, n_pix, n_nodes)
    assert np.allclose(sysm.A.toarray(), Hd[:n_pix, :n_pix]) and np.allclose(sysm.B.toarray(), Hd[:n_pix, n_pix:])
    assert np.allclose(sysm.C, Hd[n_pix:, n_pix:]) and np.allclose(np.r_[sysm.g_d, sysm.g_c], gd)
    assert np.isclose(sysm.f, np.sum(wd * rd ** 2))


def test_pixel_block_inverts_every_block_size_and_names_the_failing_block():
    """The small-block inverses (entrywise compiled loop up to SMALL_BLOCK, LAPACK batches up to
    MAX_DENSE_COMPONENT) and the sparse LU of a larger block solve as the dense inverse does; a block that is
    not positive definite is named by its first variable, on both paths; an entry linking two components is
    refused."""
    sizes = [1, 2, 3, 5, node_schur.SMALL_BLOCK, node_schur.SMALL_BLOCK + 3, node_schur.MAX_DENSE_COMPONENT,
             node_schur.MAX_DENSE_COMPONENT + 6, 2, node_schur.SMALL_BLOCK + 3, 4]
    comp = np.repeat(np.arange(len(sizes)), sizes)
    n = len(comp)
    A = np.zeros((n, n))
    starts = np.r_[0, np.cumsum(sizes)[:-1]]
    for a0, s in zip(starts, sizes):
        X = RNG.normal(size=(s, s + 1))
        A[a0:a0 + s, a0:a0 + s] = X @ X.T + 0.05 * np.eye(s)
    blk = node_schur.PixelBlock(sp.csr_matrix(A), comp)
    g = RNG.normal(size=n)
    assert np.allclose(blk.solve(g), np.linalg.solve(A, g), rtol=1e-9, atol=1e-11)
    small = np.repeat(np.array(sizes) <= node_schur.MAX_DENSE_COMPONENT, sizes)
    Ai = np.linalg.inv(A)
    assert np.allclose(blk.small_inv.toarray(), np.where(small[:, None] & small[None, :], Ai, 0), rtol=1e-9, atol=1e-11)
    for k in (2, 5):                                   # entrywise path (3 x 3 block), LAPACK path (11 x 11)
        bad = A.copy()
        v = starts[k] + 1
        bad[v, v] = -1.0
        with pytest.raises(DegenerateError, match=f"variable {starts[k]}"):
            node_schur.PixelBlock(sp.csr_matrix(bad), comp)
    linked = A.copy()
    linked[0, 1] = linked[1, 0] = 0.1
    with pytest.raises(ValueError, match="different components"):
        node_schur.PixelBlock(sp.csr_matrix(linked), comp)


def test_patterns_reused_across_iterations_give_the_fresh_systems_and_steps():
    """The LM loop keeps one SystemPattern / BlockPattern per refinement (node_schur.PatternCache): with new
    weights and Jacobians on the same variables (and -1 = no variable), the reused pattern must give the
    same normal equations as a fresh one, and a cached LM step the same as an uncached one."""
    n_pix, n_nodes = 7, 4
    var = np.array([[0, 7, -1], [1, 8, 9], [2, 9, 10], [3, -1, 10], [6, 8, 7], [4, 7, 8], [5, 9, 10]])
    cache = node_schur.PatternCache()
    for it in range(3):
        r = RNG.normal(size=(7, 1))
        J = RNG.normal(size=(7, 1, 3))
        terms = [ResidualTerm(Linearized(r, J), RNG.uniform(0.5, 2, 7), var)]
        pat = cache.system_pattern(terms, n_pix, n_nodes)
        reused, fresh = node_schur.accumulate(terms, n_pix, n_nodes, pat), node_schur.accumulate(terms, n_pix, n_nodes)
        assert np.array_equal(reused.A.toarray(), fresh.A.toarray()) and np.array_equal(reused.C, fresh.C)
        assert np.array_equal(reused.B.toarray(), fresh.B.toarray()) and np.array_equal(reused.g_d, fresh.g_d)
        comp = np.arange(n_pix)
        lam = np.full(n_pix, 0.1 * (it + 1))
        a = node_schur.solve(reused, comp, lam, 0.1, dim=3, cache=cache)
        b = node_schur.solve(fresh, comp, lam, 0.1, dim=3)
        assert np.allclose(np.r_[a], np.r_[b], rtol=1e-12, atol=1e-14)
    assert cache.system is pat and cache.block is not None


def test_compiled_pattern_equals_unique_and_sums_in_the_order_of_bincount():
    """The compiled loops of SystemPattern / accumulate (mg_factor.kernels) against their NumPy definitions:
    products visited in (a, b, row) order without the B^T half; the pixel rows' products emitted and their
    distinct entries numbered in CSR order as np.unique numbers them; a node row's product placed in the
    dense node block by index; every entry summed in that order (bit for bit what np.bincount gives)."""
    from mg_factor.kernels import add_products, emit_products, product_positions
    n_pix, n_nodes = 40, 7
    var = np.c_[RNG.integers(-1, n_pix, (300, 2)), RNG.integers(n_pix, n_pix + n_nodes, (300, 3))]
    var[RNG.uniform(size=var.shape) < 0.1] = -1
    J = RNG.normal(size=(300, 2, 5))
    rows, cols = np.empty(var.size * 5, np.int64), np.empty(var.size * 5, np.int64)
    k = emit_products(var, n_pix, rows, cols, 0)
    ref_r, ref_c, ref_p = [], [], []
    for a in range(5):
        for b in range(5):
            for i in range(300):
                r, c = var[i, a], var[i, b]
                if r >= 0 and c >= 0 and not (r >= n_pix and c < n_pix):
                    ref_r.append(r), ref_c.append(c), ref_p.append(J[i, 0, a] * J[i, 0, b] + J[i, 1, a] * J[i, 1, b])
    ref_r, ref_c = np.array(ref_r), np.array(ref_c)
    pix = ref_r < n_pix
    assert 0 < pix.sum() < len(ref_r)
    assert k == pix.sum() and np.array_equal(rows[:k], ref_r[pix]) and np.array_equal(cols[:k], ref_c[pix])
    pos, ur, uc = product_positions(rows[:k], cols[:k], n_pix)
    n = n_pix + n_nodes
    uniq, inv = np.unique(rows[:k] * n + cols[:k], return_inverse=True)
    assert np.array_equal(pos, inv) and np.array_equal(ur * n + uc, uniq)
    ref_pos = np.empty(len(ref_r), np.int64)
    ref_pos[pix] = pos
    ref_pos[~pix] = len(uniq) + (ref_r[~pix] - n_pix) * n_nodes + ref_c[~pix] - n_pix
    h = np.zeros(len(uniq) + n_nodes * n_nodes)
    assert add_products(J, var, n_pix, pos, 0, h, len(uniq), n_nodes) == k
    assert np.array_equal(h, np.bincount(ref_pos, np.array(ref_p), minlength=len(h)))


def test_two_runs_sum_every_item_once_and_split_by_work():
    """subtract_in_two_runs: every item's share subtracted exactly once (against one run), the split at half
    the work (the first run's items carry about half of it), a single item in one run."""
    shares = RNG.normal(size=(9, 6, 6))
    work = np.array([1.0, 1, 1, 1, 10, 1, 1, 1, 1])
    calls = []

    def run(lo, hi, out):
        calls.append((lo, hi))
        out -= shares[lo:hi].sum(axis=0)
    S0 = RNG.normal(size=(6, 6))
    S = S0.copy()
    node_schur.subtract_in_two_runs(run, work, S)
    np.testing.assert_allclose(S, S0 - shares.sum(axis=0), rtol=0, atol=1e-12)
    assert sorted(calls) == [(0, 5), (5, 9)]            # the heavy item closes the first half
    calls.clear()
    S = S0.copy()
    node_schur.subtract_in_two_runs(run, work[:1], S)
    assert calls == [(0, 1)] and np.allclose(S, S0 - shares[0])
