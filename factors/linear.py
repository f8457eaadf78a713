"""Bulk linearisation -> GTSAM ``GaussianFactorGraph`` -> elimination, for the refinement's fast path.

Python ``CustomFactor``s make GTSAM call back into Python for every factor and copy Values on every call
(``../shared/notes/gtsam-python.md``). Here the residuals and Jacobians of *all* correspondences are computed
with numpy (``factors.consistency``), accumulated into a block-sparse Gauss-Newton system, and handed to GTSAM
as ``HessianFactor``s, which GTSAM orders (COLAMD or the natural order) and eliminates (Cholesky).

Keys (:class:`KeyLayout`). Scalar depth variables are packed ``D`` at a time into vector-valued GTSAM keys:
variable ``k`` lives in key ``k // D`` at offset ``k % D``. The refinement numbers per-pixel variables by
connected component (track), so a key holds whole tracks and only a track cut by a key boundary links two
neighbouring keys; without pose variables the graph is then a set of small independent cliques that GTSAM
eliminates in the natural order with no fill, and the number of Python objects per solve drops by ``D``.
Superpixel variables use ``D = 1`` and COLAMD. Free poses are 6-dof keys after the depth keys
(tangent ``xi = (omega, v)`` of ``gtsam.Pose3``), eliminated last.

Factors emitted: one ``HessianFactor`` per depth key (its diagonal block), one per linked key pair (the
off-diagonal block; zero diagonal blocks), one per (depth key, pose) and per pose (pair). The factors are
individually indefinite but sum to the PSD Gauss-Newton Hessian, which is what GTSAM's Cholesky elimination
(``EliminatePreferCholesky``, which first sums all factors on a variable) factors.

Free poses in Stage II (:class:`PoseSchurSystem`). Every Stage II half-residual sees one depth, so the depth
block of the Hessian is diagonal and the depths eliminate onto the 6N pose block in closed form (the Schur
complement, what GTSAM's elimination with the poses ordered last computes, without ~10^5 Python factor
objects); GTSAM then eliminates the reduced pose system with the linearised ``PriorFactorPose3``s, and the
depths are back-substituted. ``tests/test_pose_refine.py`` checks the step equals the full elimination's.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import gtsam
import numpy as np

from mg_factor.errors import DegenerateError


POSE_KEY_BASE = 1 << 40
"""GTSAM key of view v's pose is POSE_KEY_BASE + v (depth keys are 0 .. n_keys - 1)."""


@dataclass(frozen=True)
class KeyLayout:
    """How scalar depth variables and 6-dof poses map to GTSAM keys.

    Attributes:
        n_vars: number of scalar depth variables.
        dim: scalar variables per depth key (D).
        n_poses: number of free pose keys (0 = poses fixed).
        colamd: order with COLAMD (poses constrained last) instead of the natural order.
        n_last: the last ``n_last`` depth keys are constrained last too (before the poses): the correction
            field's nodes, so eliminating the per-pixel keys fills in only the small node system.
    """

    n_vars: int
    dim: int = 1
    n_poses: int = 0
    colamd: bool = False
    n_last: int = 0

    @property
    def n_keys(self) -> int:
        return -(-self.n_vars // self.dim)

    def pose_key(self, v: int) -> int:
        return POSE_KEY_BASE + v


@dataclass
class BlockSystem:
    """Block-sparse Gauss-Newton system  H delta = -grad  (grad = J^T W r), as blocks per key.

    G_diag (K, D, D), g (K, D) = -grad; cross_keys (P, 2) with G_cross (P, D, D) for key pairs k < l;
    dp_keys (Q, 2) [depth key, pose] with G_dp (Q, D, 6); G_pose (N, N, 6, 6), g_pose (N, 6); f = r^T W r.
    """

    G_diag: np.ndarray
    g: np.ndarray
    cross_keys: np.ndarray
    G_cross: np.ndarray
    dp_keys: np.ndarray
    G_dp: np.ndarray
    G_pose: np.ndarray
    g_pose: np.ndarray
    f: float

    def var_diag(self, layout: KeyLayout) -> np.ndarray:
        """Diagonal of H for each scalar depth variable (n_vars,)."""
        d = np.einsum("kii->ki", self.G_diag).reshape(-1)
        return d[:layout.n_vars]


@dataclass
class ResidualTerm:
    """One kind of residual block, ready to accumulate.

    Attributes:
        lin: residuals and Jacobians (``factors.consistency.Linearized``).
        weight: (n,) IRLS weight per block (Q times the Huber weight).
        var: (n, nt) scalar depth-variable index of each Jacobian column block (-1 = not a variable).
        pose: (n, npo) view index of each pose Jacobian block (None when poses are fixed).
    """

    lin: object
    weight: np.ndarray
    var: np.ndarray
    pose: Optional[np.ndarray] = None


def pack(component: np.ndarray, dim: int) -> tuple[np.ndarray, int]:
    """Slots for scalar variables so that no component of size <= dim is cut by a key boundary.

    ``component`` (n,) labels each variable (variables of one component must be contiguous in the input
    order). Components of size s <= dim go ``dim // s`` to a key; larger ones take consecutive keys.
    Returns (slot of each variable (n,), number of slots = n_keys * dim). Unused slots are padding.
    """
    n = len(component)
    if n == 0:
        return np.zeros(0, np.int64), 0
    if dim == 1:
        return np.arange(n, dtype=np.int64), n
    uniq, start, size = np.unique(component, return_index=True, return_counts=True)
    local = np.arange(n) - np.repeat(start, size)           # index of each variable inside its component
    comp_slot = np.zeros(len(uniq), np.int64)                # first slot of each component
    key = 0
    for s in np.unique(size):
        cs = np.flatnonzero(size == s)
        if s <= dim:
            per = dim // s
            rank = np.arange(len(cs))
            comp_slot[cs] = (key + rank // per) * dim + (rank % per) * s
            key += -(-len(cs) // per)
        else:
            nk = -(-s // dim)
            comp_slot[cs] = (key + np.arange(len(cs)) * nk) * dim
            key += nk * len(cs)
    return np.repeat(comp_slot, size) + local, key * dim


def _row_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """sum_m a[n, m] * b[n, m, ...] for a small m (faster than einsum for m = 2, 3)."""
    out = a[:, 0, None] * b[:, 0] if b.ndim == 3 else a[:, 0] * b[:, 0]
    for k in range(1, a.shape[1]):
        out = out + (a[:, k, None] * b[:, k] if b.ndim == 3 else a[:, k] * b[:, k])
    return out


def _pose_tuple_groups(pose: np.ndarray, col: np.ndarray, n_poses: int):
    """Rows grouped by their tuple of pose indices (a view pair): yields (row selector, pose tangent columns).

    The selector is a slice when a group's rows are contiguous (no gather copy), else an index array.
    """
    n, npo = pose.shape
    code = pose @ (n_poses ** np.arange(npo))
    order = np.argsort(code, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(code[order]) != 0])
    for s0, s1 in zip(starts, np.r_[starts[1:], n]):
        rows = order[s0:s1]
        sl = slice(rows[0], rows[-1] + 1) if rows[-1] - rows[0] == s1 - s0 - 1 else rows
        yield sl, col[rows[0]]


def accumulate(terms: Sequence[ResidualTerm], layout: KeyLayout, var_slots: Optional[np.ndarray] = None,
               describe_slot=None, empty: Optional[list] = None) -> BlockSystem:
    """Sum J^T W J and J^T W r of all terms into the block structure of ``layout`` (vectorised).

    ``var_slots``: the slots that hold a variable (default: the first ``layout.n_vars``). The other slots
    are padding of the packed keys: they get an identity diagonal and a zero gradient, so they solve to 0.
    A variable slot without any information (zero Hessian diagonal: no term with non-zero weight sees it) is
    a ``DegenerateError`` naming it (``describe_slot(slot)``), never silently padded: its step and its
    marginal would be meaningless. With a list ``empty`` such slots are instead appended to it and held
    (identity diagonal, zero gradient: step 0): the caller's documented skip.
    """
    D, K, N = layout.dim, layout.n_keys, layout.n_poses
    diag_idx, diag_val, cross_a, cross_b, cross_val = [], [], [], [], []
    grad_idx, grad_val = [], []
    dp_var, dp_pose, dp_val, gp_idx, gp_val = [], [], [], [], []
    H_pp = np.zeros((6 * N, 6 * N))
    f = 0.0
    for t in terms:
        if len(t.weight) == 0:
            continue
        sw = np.sqrt(t.weight)
        Jt = t.lin.J_theta * sw[:, None, None]          # (n, m, nt)
        rw = t.lin.r * sw[:, None]                        # (n, m)
        f += float(np.sum(rw * rw))
        nt = Jt.shape[2]
        for a in range(nt):
            va = t.var[:, a]
            ok_a = va >= 0
            grad_idx.append(va[ok_a])
            grad_val.append(np.einsum("nm,nm->n", Jt[:, :, a], rw)[ok_a])
            for b in range(nt):
                vb = t.var[:, b]
                ok = ok_a & (vb >= 0)
                h = np.einsum("nm,nm->n", Jt[:, :, a], Jt[:, :, b])[ok]
                xa, xb = va[ok], vb[ok]
                ka, kb = xa // D, xb // D
                same = ka == kb
                diag_idx.append(ka[same] * D * D + (xa[same] % D) * D + xb[same] % D)
                diag_val.append(h[same])
                lo = ka < kb                              # the transpose comes from the (b, a) pass
                cross_a.append(xa[lo]); cross_b.append(xb[lo]); cross_val.append(h[lo])
        if t.pose is not None and N:
            n, m, npo, _ = t.lin.J_pose.shape
            Jp = (t.lin.J_pose * sw[:, None, None, None]).reshape(n, m, npo * 6)   # (n, m, npo * 6)
            col = (t.pose[:, :, None] * 6 + np.arange(6)).reshape(n, npo * 6)     # pose tangent coordinate
            gp_idx.append(col.ravel())
            gp_val.append(_row_dot(rw, Jp).ravel())
            for a in range(nt):
                va = t.var[:, a]
                ok = va >= 0
                val = _row_dot(Jt[:, :, a], Jp)[ok].reshape(-1, 6)              # (n_ok * npo, 6)
                dp_var.append(np.repeat(va[ok], npo)); dp_pose.append(t.pose[ok].ravel()); dp_val.append(val)
            # pose-pose blocks: one BLAS product per distinct tuple of poses (a view pair)
            for sl, cols in _pose_tuple_groups(t.pose, col, N):
                A = Jp[sl].reshape(-1, npo * 6)
                H_pp[np.ix_(cols, cols)] += A.T @ A
    cat = lambda xs, dt=float: np.concatenate(xs) if xs else np.zeros(0, dt)
    G_diag = np.bincount(cat(diag_idx, int), cat(diag_val), minlength=K * D * D).reshape(K, D, D)
    g = -np.bincount(cat(grad_idx, int), cat(grad_val), minlength=K * D).reshape(K, D)
    # cross blocks between different depth keys
    ca, cb, cv = cat(cross_a, int), cat(cross_b, int), cat(cross_val)
    if len(ca):
        code = (ca // D) * K + cb // D
        uniq, inv = np.unique(code, return_inverse=True)
        cross_keys = np.stack([uniq // K, uniq % K], axis=1)
        G_cross = np.bincount(inv * D * D + (ca % D) * D + cb % D, cv,
                              minlength=len(uniq) * D * D).reshape(-1, D, D)
    else:
        cross_keys, G_cross = np.zeros((0, 2), int), np.zeros((0, D, D))
    if N:
        dv, dpp = cat(dp_var, int), cat(dp_pose, int)
        dval = np.concatenate(dp_val) if dp_val else np.zeros((0, 6))
        code = (dv // D) * N + dpp
        uniq, inv = np.unique(code, return_inverse=True)
        dp_keys = np.stack([uniq // N, uniq % N], axis=1)
        idx = ((inv * D + dv % D)[:, None] * 6 + np.arange(6)).ravel()
        G_dp = np.bincount(idx, dval.ravel(), minlength=len(uniq) * D * 6).reshape(-1, D, 6)
        G_pose = np.ascontiguousarray(H_pp.reshape(N, 6, N, 6).transpose(0, 2, 1, 3))
        g_pose = -np.bincount(cat(gp_idx, int), cat(gp_val), minlength=N * 6).reshape(N, 6)
    else:
        dp_keys, G_dp = np.zeros((0, 2), int), np.zeros((0, D, 6))
        G_pose, g_pose = np.zeros((0, 0, 6, 6)), np.zeros((0, 6))
    dg = np.einsum("kii->ki", G_diag)                       # (K, D) view: writes go to G_diag
    is_var = np.zeros(K * D, bool)
    if var_slots is None:
        is_var[:layout.n_vars] = True
    else:
        is_var[np.asarray(var_slots, np.int64)] = True
    is_var = is_var.reshape(K, D)
    no_info = np.flatnonzero(is_var & ~(dg > 0))
    if len(no_info) and empty is None:
        what = describe_slot(int(no_info[0])) if describe_slot else f"scalar slot {int(no_info[0])}"
        raise DegenerateError(f"refinement: {len(no_info)} variable(s) without information (no factor with a "
                              f"non-zero weight sees them), e.g. {what}")
    if len(no_info):
        empty.extend(no_info.tolist())
        is_var.reshape(-1)[no_info] = False
    dg[~is_var] = 1.0                                        # padding slots of packed keys: solve to 0
    return BlockSystem(G_diag, g, cross_keys, G_cross, dp_keys, G_dp, G_pose, g_pose, f)


def damped(system: BlockSystem, layout: KeyLayout, lam_var: np.ndarray, lam_pose: float = 0.0,
           min_diag: float = 1e-12) -> BlockSystem:
    """Levenberg-Marquardt copy: H_kk += lam * (H_kk + min_diag) per scalar variable (and per pose)."""
    K, D = layout.n_keys, layout.dim
    lam = np.zeros(K * D)
    lam[:layout.n_vars] = lam_var
    G = system.G_diag.copy()
    dg = np.einsum("kii->ki", G)
    dg += lam.reshape(K, D) * (dg + min_diag) + min_diag
    Gp = system.G_pose.copy()
    for v in range(layout.n_poses):
        d6 = np.einsum("ii->i", Gp[v, v])
        d6 += lam_pose * (d6 + min_diag)
    return BlockSystem(G, system.g, system.cross_keys, system.G_cross, system.dp_keys, system.G_dp,
                       Gp, system.g_pose, system.f)


def to_graph(system: BlockSystem, layout: KeyLayout,
             extra: Sequence[gtsam.GaussianFactor] = ()) -> gtsam.GaussianFactorGraph:
    """GTSAM GaussianFactorGraph of HessianFactors for ``system`` (plus e.g. linearised pose priors)."""
    graph = gtsam.GaussianFactorGraph()
    D = layout.dim
    zD, z6, zDD, z66 = np.zeros(D), np.zeros(6), np.zeros((D, D)), np.zeros((6, 6))
    HF = gtsam.HessianFactor
    f0 = system.f
    for k in range(layout.n_keys):
        graph.add(HF(k, system.G_diag[k], system.g[k], f0))
        f0 = 0.0
    for (k, l), G in zip(system.cross_keys, system.G_cross):
        graph.add(HF(int(k), int(l), zDD, G, zD, zDD, zD, 0.0))
    N = layout.n_poses
    for (k, v), G in zip(system.dp_keys, system.G_dp):
        graph.add(HF(int(k), layout.pose_key(int(v)), zDD, G, zD, z66, z6, 0.0))
    for v in range(N):
        graph.add(HF(layout.pose_key(v), system.G_pose[v, v], system.g_pose[v], 0.0))
        for w in range(v + 1, N):
            if np.any(system.G_pose[v, w]):
                graph.add(HF(layout.pose_key(v), layout.pose_key(w), z66, system.G_pose[v, w], z6, z66, z6, 0.0))
    for fct in extra:
        graph.add(fct)
    return graph


def ordering(graph: gtsam.GaussianFactorGraph, layout: KeyLayout) -> gtsam.Ordering:
    """Natural order (depth keys, then poses) or COLAMD with the poses constrained last."""
    if layout.colamd:
        last = list(range(layout.n_keys - layout.n_last, layout.n_keys)) + [layout.pose_key(v)
                                                                             for v in range(layout.n_poses)]
        if last:
            return gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(graph, last)
        return gtsam.Ordering.ColamdGaussianFactorGraph(graph)
    o = gtsam.Ordering()
    for k in range(layout.n_keys):
        o.push_back(k)
    for v in range(layout.n_poses):
        o.push_back(layout.pose_key(v))
    return o


def eliminate(graph: gtsam.GaussianFactorGraph, layout: KeyLayout, describe_key=None) -> gtsam.GaussianBayesNet:
    """Sequential elimination with GTSAM; a singular system becomes a ``DegenerateError`` naming the key."""
    try:
        return graph.eliminateSequential(ordering(graph, layout))
    except RuntimeError as exc:  # gtsam.IndeterminantLinearSystemException derives from RuntimeError
        msg = str(exc)
        raise DegenerateError("refinement: the linear system is singular (a variable is unconstrained: "
                              f"{describe_key(msg) if describe_key else msg.splitlines()[0]})") from exc


def solve(system: BlockSystem, layout: KeyLayout, extra=(), describe_key=None):
    """Eliminate with GTSAM and back-substitute: (delta_theta (n_vars,), delta_pose (N, 6), bayes_net)."""
    graph = to_graph(system, layout, extra)
    bn = eliminate(graph, layout, describe_key)
    vv = bn.optimize()
    x = vv.vector(list(range(layout.n_keys))).ravel()[:layout.n_vars]
    dp = np.array([vv.at(layout.pose_key(v)) for v in range(layout.n_poses)]).reshape(-1, 6)
    return x, dp, bn


@dataclass
class PoseSchurSystem:
    """Gauss-Newton system whose depth block is diagonal (every residual block sees one depth variable, e.g.
    Stage II), kept in the form that eliminates the depths onto the poses in closed form.

    h (n,) diagonal of H_dd; g (n,) = -grad_d; Bt (6N, n) = H_pd (row 6 v + k: tangent coordinate k of pose
    v, column: depth variable); H_pp (6N, 6N); g_p (6N,) = -grad_p; f = r^T W r.
    """

    h: np.ndarray
    g: np.ndarray
    Bt: np.ndarray
    H_pp: np.ndarray
    g_p: np.ndarray
    f: float


def accumulate_pose_schur(terms: Sequence[ResidualTerm], n_vars: int, n_poses: int) -> PoseSchurSystem:
    """Sum J^T W J and J^T W r of terms with one depth column each (``var`` (n, 1)) and optional poses.

    Linear in the number of residual blocks: per-block products only for the (depth, pose) coupling, and the
    pose block as one BLAS product per distinct tuple of poses (a view pair and direction).
    """
    N, P = n_poses, 6 * n_poses
    h = np.zeros(n_vars); g = np.zeros(n_vars)
    Bt = np.zeros(P * n_vars); H_pp = np.zeros((P, P)); g_p = np.zeros(P)
    f = 0.0
    for t in terms:
        n = len(t.weight)
        if n == 0:
            continue
        if t.var.shape[1] != 1:
            raise ValueError("accumulate_pose_schur: every residual block must see exactly one depth variable")
        w, r = t.weight, t.lin.r
        Jt = t.lin.J_theta[:, :, 0]                          # (n, m)
        wJt, wr = Jt * w[:, None], r * w[:, None]
        f += float(np.sum(wr * r))
        v = t.var[:, 0]
        ok = v >= 0
        vo = v[ok]
        h += np.bincount(vo, _row_dot(wJt, Jt)[ok], minlength=n_vars)
        g -= np.bincount(vo, _row_dot(wJt, r)[ok], minlength=n_vars)
        if t.pose is None or not N:
            continue
        _, m, npo, _ = t.lin.J_pose.shape
        Jp = t.lin.J_pose.reshape(n, m, npo * 6)
        col = (t.pose[:, :, None] * 6 + np.arange(6)).reshape(n, npo * 6)    # pose tangent coordinate
        g_p -= np.bincount(col.ravel(), _row_dot(wr, Jp).ravel(), minlength=P)
        Bt += np.bincount((col[ok] * n_vars + vo[:, None]).ravel(), _row_dot(wJt, Jp)[ok].ravel(),
                          minlength=P * n_vars)
        for sl, cols in _pose_tuple_groups(t.pose, col, N):
            A = Jp[sl].reshape(-1, npo * 6)                                       # (rows * m, npo * 6)
            Aw = (Jp[sl] * w[sl, None, None]).reshape(-1, npo * 6)
            H_pp[np.ix_(cols, cols)] += A.T @ Aw
    return PoseSchurSystem(h, g, Bt.reshape(P, n_vars), H_pp, g_p, f)


def solve_pose_schur(system: PoseSchurSystem, layout: KeyLayout, lam_var, lam_pose: float = 0.0, extra=(),
                     describe_key=None, min_diag: float = 1e-12):
    """Levenberg-Marquardt step of a :class:`PoseSchurSystem`: eliminate the depths in closed form (Schur
    complement onto the 6N pose block), let GTSAM eliminate the reduced pose system together with the pose
    priors ``extra`` (linearised ``PriorFactorPose3``), back-substitute the depths.

    Damping as :func:`damped`: H_kk += lam (H_kk + min_diag) (+ min_diag on depths). Variables no residual
    touches solve to 0. Returns (delta_theta (n_vars,), delta_pose (N, 6)).
    """
    N = layout.n_poses
    h = system.h + np.asarray(lam_var) * (system.h + min_diag) + min_diag
    h = np.where(system.h > 0, h, 1.0)
    Bi = system.Bt / h
    S = system.H_pp - Bi @ system.Bt.T
    S = 0.5 * (S + S.T)
    S[np.diag_indices_from(S)] += lam_pose * (np.diag(system.H_pp) + min_diag)
    rhs = system.g_p - Bi @ system.g
    graph = gtsam.GaussianFactorGraph()
    z6 = np.zeros(6)
    for v in range(N):
        sv = slice(6 * v, 6 * v + 6)
        graph.add(gtsam.HessianFactor(layout.pose_key(v), S[sv, sv], rhs[sv], 0.0))
        for w in range(v + 1, N):
            sw_ = slice(6 * w, 6 * w + 6)
            if np.any(S[sv, sw_]):
                graph.add(gtsam.HessianFactor(layout.pose_key(v), layout.pose_key(w), np.zeros((6, 6)), S[sv, sw_],
                                              z6, np.zeros((6, 6)), z6, 0.0))
    for fct in extra:
        graph.add(fct)
    o = gtsam.Ordering()
    for v in range(N):
        o.push_back(layout.pose_key(v))
    try:
        vv = graph.eliminateSequential(o).optimize()
    except RuntimeError as exc:
        msg = str(exc)
        raise DegenerateError("refinement: the linear system is singular (a variable is unconstrained: "
                              f"{describe_key(msg) if describe_key else msg.splitlines()[0]})") from exc
    dp = np.array([vv.at(layout.pose_key(v)) for v in range(N)]).reshape(N, 6)
    dx = (system.g - dp.ravel() @ system.Bt) / h
    return dx, dp


def solve_scipy(system: BlockSystem, layout: KeyLayout, keep: Optional[list] = None):
    """The same system assembled as a scipy.sparse matrix and solved with SuperLU (benchmark reference).
    ``keep``: when a list, SuperLU's factorisation is appended to it (for further right-hand sides)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    K, D, N = layout.n_keys, layout.dim, layout.n_poses
    rows, cols, vals = [], [], []
    kk, ii, jj = np.meshgrid(np.arange(K), np.arange(D), np.arange(D), indexing="ij")
    rows.append((kk * D + ii).ravel()); cols.append((kk * D + jj).ravel()); vals.append(system.G_diag.ravel())
    if len(system.cross_keys):
        P = len(system.cross_keys)
        pk, ii, jj = np.meshgrid(np.arange(P), np.arange(D), np.arange(D), indexing="ij")
        r = system.cross_keys[pk, 0] * D + ii
        c = system.cross_keys[pk, 1] * D + jj
        v = system.G_cross.ravel()
        rows += [r.ravel(), c.ravel()]; cols += [c.ravel(), r.ravel()]; vals += [v, v]
    n = K * D + 6 * N
    if N:
        Q = len(system.dp_keys)
        qk, ii, jj = np.meshgrid(np.arange(Q), np.arange(D), np.arange(6), indexing="ij")
        r = system.dp_keys[qk, 0] * D + ii
        c = K * D + system.dp_keys[qk, 1] * 6 + jj
        v = system.G_dp.ravel()
        rows += [r.ravel(), c.ravel()]; cols += [c.ravel(), r.ravel()]; vals += [v, v]
        Gp = system.G_pose.transpose(0, 2, 1, 3).reshape(6 * N, 6 * N)
        pr, pc = np.nonzero(np.ones_like(Gp))
        rows.append(K * D + pr); cols.append(K * D + pc); vals.append(Gp.ravel())
    H = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    rhs = np.concatenate([system.g.ravel(), system.g_pose.ravel()])
    if keep is None:
        x = spla.spsolve(H, rhs)
    else:
        lu = spla.splu(H)
        keep.append(lu)
        x = lu.solve(rhs)
    return x[:layout.n_vars], x[K * D:].reshape(-1, 6)
