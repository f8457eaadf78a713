"""Numba kernels of hot per-point loops outside the grasping code, imported lazily by their callers (so that
light modules such as ``mg_factor.geometry`` do not load Numba on import). The gripper's box counts live in
``mg_factor.grasping.collision``."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def add_seen_through(points, M, m, near, tol_m, counts):
    """counts[i] += 1 where view (M, m) sees through point i: with (u z, v z, z) = M p - m, z > 1e-6, the
    rounded pixel (u, v) inside ``near`` (H x W window-minimum depth, inf = none) and near[v, u] > z + tol.

    ``seen_through``'s per-view test as one loop over the points: its NumPy passes over 2.4e5 points took
    about 10 ms per view (products, divisions, rounding, masks, a gather)."""
    H, W = near.shape
    for i in range(points.shape[0]):
        x, y, w = points[i, 0], points[i, 1], points[i, 2]
        z = M[2, 0] * x + M[2, 1] * y + M[2, 2] * w - m[2]
        if not z > 1e-6:
            continue
        u = np.rint((M[0, 0] * x + M[0, 1] * y + M[0, 2] * w - m[0]) / z)
        v = np.rint((M[1, 0] * x + M[1, 1] * y + M[1, 2] * w - m[1]) / z)
        if not (u >= 0 and u < W and v >= 0 and v < H):
            continue
        s = near[int(v), int(u)]
        if s != np.inf and s > z + tol_m:
            counts[i] += 1


# ---------------------------------------------------------------------------------------------------------------
# Normal equations of the coupled graph (``factors.node_schur.SystemPattern`` / ``accumulate``). A term's
# products J_a^T J_b are visited in (a, b, row) order -- the order of the NumPy code these loops replaced, so
# every entry is summed in the same order and the system is the same bit for bit. Products of a node row
# with a pixel column (the B^T half) are skipped: they are never summed. Only the pixel rows' products (A and
# B) need a stored position; a node row's product with a node column goes straight to the dense block C.

@njit(cache=True, nogil=True, inline="always")
def _pixel_row(r, c, n_pix):
    """Whether the product of entries (r, c) is a pixel row's (an entry of A or B): both variables present,
    the row a pixel's. The one test of ``emit_products`` and ``add_products``, whose product indices must
    agree."""
    return r >= 0 and c >= 0 and r < n_pix


@njit(cache=True, nogil=True)
def emit_products(var, n_pix, out_r, out_c, start):
    """Write the (row, column) of every pixel-row product of one term (variables ``var`` (n, nt), -1 = none)
    to out_r / out_c from ``start``; returns the next free index."""
    n, nt = var.shape
    k = start
    for a in range(nt):
        for b in range(nt):
            for i in range(n):
                r, c = var[i, a], var[i, b]
                if not _pixel_row(r, c, n_pix):
                    continue
                out_r[k] = r
                out_c[k] = c
                k += 1
    return k


@njit(cache=True, nogil=True)
def product_positions(rows, cols, n_pix):
    """Positions of the pixel-row products (rows, cols) among the pixel rows' distinct entries in CSR order
    (row, then column ascending). Returns (position of each product, row and column of each distinct
    entry)."""
    m = rows.shape[0]
    cnt = np.zeros(n_pix + 1, np.int64)
    for k in range(m):
        cnt[rows[k] + 1] += 1
    for r in range(n_pix):
        cnt[r + 1] += cnt[r]
    fill = cnt[:-1].copy()
    order = np.empty(m, np.int64)
    for k in range(m):
        r = rows[k]
        order[fill[r]] = k
        fill[r] += 1
    pos = np.empty(m, np.int64)
    uniq_r = np.empty(m, np.int64)
    uniq_c = np.empty(m, np.int64)
    nu = 0
    for r in range(n_pix):
        a0, a1 = cnt[r], cnt[r + 1]
        for i in range(a0 + 1, a1):                  # insertion sort of the row's products by column
            k = order[i]
            j = i - 1
            while j >= a0 and cols[order[j]] > cols[k]:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = k
        last = -1
        for i in range(a0, a1):
            k = order[i]
            if cols[k] != last:
                last = cols[k]
                uniq_r[nu] = r
                uniq_c[nu] = last
                nu += 1
            pos[k] = nu - 1
    return pos, uniq_r[:nu], uniq_c[:nu]


@njit(cache=True, nogil=True)
def add_products(Jw, var, n_pix, pos, start, h, c_off, n_nodes):
    """Sum (J_a^T J_b) of row i of one term (``Jw`` (n, m, nt): the weighted Jacobians) into h: a pixel row's
    product k (in the order of ``emit_products``, from ``start``) at pos[k], a node row's product with a
    node column at c_off + its row-major index in the dense node block. Returns the next product index."""
    n, m, nt = Jw.shape
    k = start
    for a in range(nt):
        for b in range(nt):
            for i in range(n):
                r, c = var[i, a], var[i, b]
                if r < 0 or c < 0 or (r >= n_pix and c < n_pix):      # absent, or the B^T half
                    continue
                p = Jw[i, 0, a] * Jw[i, 0, b]
                for q in range(1, m):
                    p += Jw[i, q, a] * Jw[i, q, b]
                if _pixel_row(r, c, n_pix):
                    h[pos[k]] += p
                    k += 1
                else:
                    h[c_off + (r - n_pix) * n_nodes + (c - n_pix)] += p
    return k


# ---------------------------------------------------------------------------------------------------------------
# Inverses of the small diagonal blocks of the coupled graph's pixel block (``factors.node_schur.PixelBlock``).

@njit(cache=True, nogil=True)
def small_block_inverses(indptr, indices, data, starts, sizes, max_entrywise, max_size, out, out_off):
    """Dense diagonal blocks of the CSR matrix (indptr, indices, data) up to ``max_size`` variables, written
    row-major to out[out_off[b]:]. Blocks up to ``max_entrywise`` are replaced by their inverse (Cholesky,
    L^-1 by forward substitution, then L^-T L^-1, every sum in the order of the vectorised NumPy batches this
    loop replaced, which gave the same inverses bit for bit); larger ones are left as the block for the
    caller's LAPACK batch.

    Returns (status, variable): (0, -1) done; (1, start of the block) a block that is not positive definite;
    (2, row) an entry outside its row's block."""
    for b in range(starts.shape[0]):
        a0, s = starts[b], sizes[b]
        if s > max_size:
            for r in range(a0, a0 + s):
                for p in range(indptr[r], indptr[r + 1]):
                    if indices[p] < a0 or indices[p] >= a0 + s:
                        return 2, r
            continue
        o = out_off[b]
        for q in range(s * s):
            out[o + q] = 0.0
        for i in range(s):
            r = a0 + i
            for p in range(indptr[r], indptr[r + 1]):
                c = indices[p] - a0
                if c < 0 or c >= s:
                    return 2, r
                out[o + i * s + c] = data[p]
        if s > max_entrywise:
            continue
        L = np.zeros((s, s))
        for j in range(s):
            acc = 0.0
            for k in range(j):
                acc += L[j, k] * L[j, k]
            d = out[o + j * s + j] - acc
            if not d > 0.0:
                return 1, a0
            L[j, j] = np.sqrt(d)
            for i in range(j + 1, s):
                acc = 0.0
                for k in range(j):
                    acc += L[i, k] * L[j, k]
                L[i, j] = (out[o + i * s + j] - acc) / L[j, j]
        Li = np.zeros((s, s))
        for i in range(s):
            Li[i, i] = 1.0 / L[i, i]
            for j in range(i):
                acc = 0.0
                for k in range(j, i):
                    acc += L[i, k] * Li[k, j]
                Li[i, j] = -acc / L[i, i]
        for i in range(s):
            for j in range(i + 1):
                acc = 0.0
                for k in range(i, s):
                    acc += Li[k, i] * Li[k, j]
                out[o + i * s + j] = acc
                out[o + j * s + i] = acc
    return 0, -1


# ---------------------------------------------------------------------------------------------------------------
# Edge-aware propagation onto pixels without a variable (``mg_factor.refine.neighbour_average``).

@njit(cache=True, nogil=True)
def edge_aware_exponents(Lp, src, off, spatial, a_edge, out):
    """out[i * n_off + o] = spatial[o] - (Lp[src[i] + off[o]] - Lp[src[i]])^2 a_edge: the log weight of source i
    at disc offset o. ``Lp`` (the padded image's log depth) and ``a_edge`` are float32, so the edge term is
    float32 as in the NumPy expression this replaced; NumPy's exp then gives the same weights bit for bit."""
    n = off.shape[0]
    for i in range(src.shape[0]):
        s = src[i]
        ls = Lp[s]
        for o in range(n):
            d = Lp[s + off[o]] - ls
            out[i * n + o] = spatial[o] - d * d * a_edge


@njit(cache=True, nogil=True)
def edge_aware_scatter(src, off, w, values, wsum, w2, num):
    """For every source i and offset o, in that order (the order of the ``bincount`` calls this replaced, so the
    sums are the same bit for bit): t = src[i] + off[o], wsum[t] += w, w2[t] += w^2, num[t, :] += w values[i],
    with w = w[i * n_off + o]. (Computing the exp inside this loop was 3x slower than NumPy's exp beside it.)"""
    n = off.shape[0]
    k = values.shape[1]
    for i in range(src.shape[0]):
        s = src[i]
        for o in range(n):
            x = w[i * n + o]
            if x == 0.0:        # adds nothing (+-0 leaves every sum as it is); common across depth edges
                continue
            t = s + off[o]
            wsum[t] += x
            w2[t] += x * x
            for c in range(k):
                num[t, c] += x * values[i, c]


# ---------------------------------------------------------------------------------------------------------------
# Radius outlier filter (``mg_factor.fuse.radius_outlier_mask``)

NEAR_FIRST_OFFSETS = np.array(sorted(((i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)),
                                     key=lambda o: o[0] * o[0] + o[1] * o[1] + o[2] * o[2]), np.int64)
"""The 27 cell offsets, the query's own cell first, then faces, edges, corners (most neighbours come first)."""


@njit(cache=True, nogil=True)
def has_neighbours(points_sorted, query_xyz, query_ijk, origin, dims, keys_sorted, radius, need, offsets, out):
    """out[q] = whether at least ``need`` points (the query point itself included) lie strictly within
    ``radius`` of ``query_xyz[q]`` (integer cell ``query_ijk[q]`` of the grid of edge ``radius`` at ``origin``).
    ``keys_sorted``: the points' row-major cell keys in ascending order, ``points_sorted`` the points in that
    order. Visits the 27 cells around the query in ``offsets`` order (``NEAR_FIRST_OFFSETS``), skips those farther
    than ``radius`` from it, and stops as soon as ``need`` are found (a k-d tree's k-nearest query finds all
    ``need`` nearest, which in a dense cloud are a small share of the thousands inside the radius)."""
    r2 = radius * radius
    for q in range(query_xyz.shape[0]):
        n = 0
        for t in range(offsets.shape[0]):
            gap2 = 0.0
            inside = True
            for ax in range(3):
                c = query_ijk[q, ax] + offsets[t, ax]
                if c < 0 or c >= dims[ax]:
                    inside = False
                    break
                lo = origin[ax] + c * radius
                g = lo - query_xyz[q, ax] if offsets[t, ax] > 0 else (query_xyz[q, ax] - (lo + radius)
                                                                      if offsets[t, ax] < 0 else 0.0)
                g -= 1e-9 * radius          # slack for the rounding of the cell bounds: prune only surely far cells
                if g > 0.0:
                    gap2 += g * g
            if not inside or gap2 >= r2:
                continue
            key = ((query_ijk[q, 0] + offsets[t, 0]) * dims[1] + query_ijk[q, 1] + offsets[t, 1]) * dims[2] \
                + query_ijk[q, 2] + offsets[t, 2]
            a = np.searchsorted(keys_sorted, key)
            while a < keys_sorted.shape[0] and keys_sorted[a] == key:
                dx = points_sorted[a, 0] - query_xyz[q, 0]
                dy = points_sorted[a, 1] - query_xyz[q, 1]
                dz = points_sorted[a, 2] - query_xyz[q, 2]
                if dx * dx + dy * dy + dz * dz < r2:
                    n += 1
                    if n >= need:
                        break
                a += 1
            if n >= need:
                break
        out[q] = n >= need


# ---------------------------------------------------------------------------------------------------------------
# Schur complement of the coupled system (``factors.node_schur._reduced``)

@njit(cache=True, nogil=True)
def subtract_bt_ainv_b(inv_indptr, inv_indices, inv_data, b_indptr, b_indices, b_data, S, lo, hi):
    """S -= B^T M B over the pixel rows lo .. hi - 1, for the sparse M (CSR, the pixel block's small-block
    inverses) and B (CSR, pixel rows x node columns), S dense. Row by row: x_i = M_i B (a sparse accumulator
    over the nodes), then S[p, :] -= B_ip x_i for the non-zeros p of B_i -- SciPy's M B and B^T (M B) without
    forming either."""
    n_nodes = S.shape[0]
    x = np.zeros(n_nodes)
    mark = np.full(n_nodes, -1, np.int64)
    touched = np.empty(n_nodes, np.int64)
    for i in range(lo, hi):
        nt = 0
        for e in range(inv_indptr[i], inv_indptr[i + 1]):
            j = inv_indices[e]
            m = inv_data[e]
            for b in range(b_indptr[j], b_indptr[j + 1]):
                q = b_indices[b]
                if mark[q] != i:
                    mark[q] = i
                    x[q] = 0.0
                    touched[nt] = q
                    nt += 1
                x[q] += m * b_data[b]
        for a in range(b_indptr[i], b_indptr[i + 1]):
            p = b_indices[a]
            bp = b_data[a]
            for t in range(nt):
                q = touched[t]
                S[p, q] -= bp * x[q]


# ---------------------------------------------------------------------------------------------------------------
# Marginal variances of the coupled graph (``factors.node_schur.marginals``, ``mg_factor.uncertainty``)

@njit(cache=True, nogil=True)
def row_quadratic_forms(indptr, indices, data, Sig, out):
    """out[i] = x_i^T Sig x_i for every row x_i of the CSR matrix (indptr, indices, data), Sig dense."""
    for i in range(indptr.shape[0] - 1):
        acc = 0.0
        for a in range(indptr[i], indptr[i + 1]):
            p, xa = indices[a], data[a]
            for b in range(indptr[i], indptr[i + 1]):
                acc += xa * Sig[p, indices[b]] * data[b]
        out[i] = acc


# ---------------------------------------------------------------------------------------------------------------
# Banded Cholesky of the pixel block's tracks (``factors.node_schur.BandedBlock``). Tracks are numbered by
# reverse Cuthill-McKee (``factors.variables``), so each block is banded: on the 9-view demo scene the median
# bandwidth of the 9-64 variable tracks is 5, of the longer ones 19 (max 95). L is stored by rows,
# L[i, i - d] at off + i * (p + 1) + d for d = 0..p (p the block's bandwidth).

@njit(cache=True, nogil=True)
def banded_factor(indptr, indices, data, bstart, bsize, bbw, boff, L):
    """Cholesky factors of every block (rows bstart[b] .. + bsize[b] of the CSR matrix) into ``L``; returns
    (0, -1), or (1, row) for the first row whose block is not positive definite."""
    for b in range(bstart.shape[0]):
        a, s, p, o = bstart[b], bsize[b], bbw[b], boff[b]
        w = p + 1
        for i in range(s):                                  # the band of A, by rows
            for d in range(w):
                L[o + i * w + d] = 0.0
            for e in range(indptr[a + i], indptr[a + i + 1]):
                d = i - (indices[e] - a)
                if d >= 0:
                    L[o + i * w + d] = data[e]
        for i in range(s):
            j0 = i - p if i - p > 0 else 0
            for j in range(j0, i + 1):
                acc = L[o + i * w + (i - j)]
                for k in range(j0, j):                       # both rows' bands start at or before j0
                    acc -= L[o + i * w + (i - k)] * L[o + j * w + (j - k)]
                if j < i:
                    L[o + i * w + (i - j)] = acc / L[o + j * w]
                else:
                    if not acc > 0.0:
                        return 1, a + i
                    L[o + i * w] = np.sqrt(acc)
    return 0, -1


@njit(cache=True, nogil=True, inline="always")
def _banded_solve_vector(L, o, s, p, x):
    """Solve L L^T y = x in place for one block (forward, then backward substitution along its band)."""
    w = p + 1
    for i in range(s):
        k0 = i - p if i - p > 0 else 0
        for m in range(k0, i):
            x[i] -= L[o + i * w + (i - m)] * x[m]
        x[i] /= L[o + i * w]
    for i in range(s - 1, -1, -1):
        k1 = i + p if i + p < s - 1 else s - 1
        for m in range(i + 1, k1 + 1):
            x[i] -= L[o + m * w + (m - i)] * x[m]
        x[i] /= L[o + i * w]


@njit(cache=True, nogil=True)
def banded_solve(L, bstart, bsize, bbw, boff, b, x):
    """x = A^-1 b on the rows of the blocks, block by block, from the factors of :func:`banded_factor` (the
    other rows of x untouched)."""
    for q in range(bstart.shape[0]):
        a, s = bstart[q], bsize[q]
        for i in range(a, a + s):
            x[i] = b[i]
        _banded_solve_vector(L, boff[q], s, bbw[q], x[a:a + s])


@njit(cache=True, nogil=True)
def banded_subtract_bt_ainv_b(L, bstart, bsize, bbw, boff, b_indptr, b_indices, b_data, S):
    """S -= B^T A^-1 B block by block, as Y^T Y with Y = L^-1 B_block (A = L L^T): the block's rows of B as
    dense columns over the nodes they touch, numbered in the order the rows first reach them, so column t is
    zero above its first row and the forward solve and the product skip those zeros (on the 9-view demo
    scene a third of the work of the full solve L^-T L^-1 B); summed locally, then into S once per block."""
    n_nodes = S.shape[0]
    local = np.full(n_nodes, -1, np.int64)
    cols = np.empty(n_nodes, np.int64)
    X = np.empty(4096)
    G = np.empty(4096)
    reach = np.empty(64, np.int64)                          # reach[i]: columns nonzero from row i on
    for q in range(bstart.shape[0]):
        a, s, p, o = bstart[q], bsize[q], bbw[q], boff[q]
        w = p + 1
        if s > reach.shape[0]:
            reach = np.empty(2 * s, np.int64)
        k = 0
        for r in range(a, a + s):
            for e in range(b_indptr[r], b_indptr[r + 1]):
                c = b_indices[e]
                if local[c] < 0:
                    local[c] = k
                    cols[k] = c
                    k += 1
            reach[r - a] = k
        if k == 0:
            continue
        if s * k > X.shape[0]:
            X = np.empty(2 * s * k)
        if k * k > G.shape[0]:
            G = np.empty(2 * k * k)
        for t in range(s * k):
            X[t] = 0.0
        for t in range(k * k):
            G[t] = 0.0
        for r in range(a, a + s):
            for e in range(b_indptr[r], b_indptr[r + 1]):
                X[(r - a) * k + local[b_indices[e]]] += b_data[e]
        for i in range(s):                                  # forward solve, row by row, then its share of Y^T Y
            ki = reach[i]
            m0 = i - p if i - p > 0 else 0
            for m in range(m0, i):
                l = L[o + i * w + (i - m)]
                for t in range(reach[m]):
                    X[i * k + t] -= l * X[m * k + t]
            d = L[o + i * w]
            for t in range(ki):
                X[i * k + t] /= d
            for t1 in range(ki):
                y = X[i * k + t1]
                if y != 0.0:
                    for t2 in range(t1, ki):
                        G[t1 * k + t2] += y * X[i * k + t2]
        for t1 in range(k):
            c1 = cols[t1]
            S[c1, c1] -= G[t1 * k + t1]
            for t2 in range(t1 + 1, k):
                g = G[t1 * k + t2]
                S[c1, cols[t2]] -= g
                S[cols[t2], c1] -= g
        for t in range(k):
            local[cols[t]] = -1
    return 0


# ---------------------------------------------------------------------------------------------------------------
# Noise of the Stage II halves (``mg_factor.uncertainty._half_noise``): Sigma = I + A A^T per half, with A the
# derivative of the reprojection residual by the source endpoint's pixel (see that module's docstring).

@njit(cache=True, nogil=True)
def half_endpoint_noise(uv, pix, ray, var, off, theta, z0_map, gu_map, gv_map, s_view, Ks, Kt, Ts, Tt, W,
                        max_off_rel, out):
    """out[h] += A_h A_h^T for the halves of one direction of one view pair (source view ``s_view``: its
    smoothed initial depth z0_map and its gradients gu_map / gv_map, flat per pixel); ``out`` (n, 2, 2)."""
    Mr = np.zeros((3, 3))                                   # R_t^T R_s, and R_t^T (c_s - c_t)
    tt = np.zeros(3)
    for a in range(3):
        for k in range(3):
            tt[a] += Tt[k, a] * (Ts[k, 3] - Tt[k, 3])
            for b in range(3):
                Mr[a, b] += Tt[k, a] * Ts[k, b]
    fx, sk, fy = Kt[0, 0], Kt[0, 1], Kt[1, 1]
    mu = Mr[:, 0] / Ks[0, 0]
    mv = Mr[:, 0] * (-Ks[0, 1] / (Ks[0, 0] * Ks[1, 1])) + Mr[:, 1] / Ks[1, 1]
    for h in range(uv.shape[0]):
        th = theta[var[h]]
        z = th * (1.0 + off[h])
        p = pix[h]
        z0 = z0_map[s_view, p]
        if z0 < 1e-12:
            z0 = 1e-12
        gu = gu_map[s_view, p] / z0
        gv = gv_map[s_view, p] / z0
        # where factors.variables disabled the offset (depth edge) the variable is the depth along the ray
        if abs(gu * (uv[h, 0] - p % W) + gv * (uv[h, 1] - p // W)) > max_off_rel:
            gu = 0.0
            gv = 0.0
        gu *= th
        gv *= th
        q0 = Mr[0, 0] * ray[h, 0] + Mr[0, 1] * ray[h, 1] + Mr[0, 2] * ray[h, 2]
        q1 = Mr[1, 0] * ray[h, 0] + Mr[1, 1] * ray[h, 1] + Mr[1, 2] * ray[h, 2]
        q2 = Mr[2, 0] * ray[h, 0] + Mr[2, 1] * ray[h, 1] + Mr[2, 2] * ray[h, 2]
        p0, p1, p2 = q0 * z + tt[0], q1 * z + tt[1], q2 * z + tt[2]
        Z = p2 if abs(p2) >= 1e-9 else 1e-9
        pa, pb = (fx * p0 + sk * p1) / Z, fy * p1 / Z
        # d p_t / d x_s = g q + z M K^-1 e, one column per image axis
        w0, w1, w2 = gu * q0 + z * mu[0], gu * q1 + z * mu[1], gu * q2 + z * mu[2]
        a00, a10 = (fx * w0 + sk * w1 - pa * w2) / Z, (fy * w1 - pb * w2) / Z
        w0, w1, w2 = gv * q0 + z * mv[0], gv * q1 + z * mv[1], gv * q2 + z * mv[2]
        a01, a11 = (fx * w0 + sk * w1 - pa * w2) / Z, (fy * w1 - pb * w2) / Z
        out[h, 0, 0] += a00 * a00 + a01 * a01
        out[h, 1, 1] += a10 * a10 + a11 * a11
        c = a00 * a10 + a01 * a11
        out[h, 0, 1] += c
        out[h, 1, 0] += c
