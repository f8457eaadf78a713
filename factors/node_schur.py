"""Gauss-Newton steps and marginals of the coupled graph: per-pixel depths eliminated in closed form onto the
correction-field nodes, the node system eliminated by GTSAM.

State ``x = [d, c]``: ``n_pix`` per-pixel depth variables, then ``n_nodes`` field nodes
(``factors.coupling``). The Hessian ``H = [[A, B], [B^T, C]]`` has a pixel block ``A`` that is block diagonal
by track (correspondences link only the variables of one connected component, and the prior is unary in
``d``), with the variables of a component numbered contiguously (``factors.variables.PixelVariables``) and
components of a few dozen variables at most. So ``A^-1`` is a batch of small dense inverses, and each step is

    S = C - B^T A^-1 B,   S dc = g_c - B^T A^-1 g_d   (GTSAM: HessianFactors over node keys, eliminated)
    dd = A^-1 (g_d - B dc)                                   (back-substitution)

the same reduction as the free-pose Stage II (``linear.solve_pose_schur``), with the nodes in the role of
the poses. Handing GTSAM the full graph instead (10^5 scalar depths packed into keys, each key touching
several node keys) fills in every conditional with ~10 node keys: measured 3 s per elimination plus 1 s of
Python factor construction for 96k variables, against well under a second here. :func:`solve` keeps the
step's factors (:class:`StepFactors`: the pixel block's, and GTSAM's Bayes net of ``S``), so the LM's next
step may be a chord step for the new gradient, at about a third of a full step's cost at 9 views
(``factors.solver.LMSettings.chord_steps``).

Marginals: ``Sigma_cc = S^-1`` from GTSAM's Bayes net of the node system (selected inversion, every node key
in one clique), and for a depth ``Var(d_i) = [A^-1]_ii + x_i^T Sigma_cc x_i`` with ``x_i`` the i-th row of
``A^-1 B`` (exact).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import gtsam
import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mg_factor.errors import DegenerateError


@dataclass
class CoupledSystem:
    """Gauss-Newton system of the coupled graph split into pixel / node blocks.

    A (n_pix x n_pix, csr, block diagonal by component), B (n_pix x n_nodes, csr), C (n_nodes x n_nodes,
    dense), g_d (n_pix,), g_c (n_nodes,) = -gradient, f = r^T W r.
    """

    A: sp.csr_matrix
    B: sp.csr_matrix
    C: np.ndarray
    g_d: np.ndarray
    g_c: np.ndarray
    f: float


class SystemPattern:
    """Sparsity structure of :func:`accumulate`'s Hessian for one set of term variables (reused by every LM
    iteration: the structure depends only on which variables the terms touch). Summing duplicate entries
    becomes an addition into fixed positions, instead of a COO -> CSR conversion per iteration.

    Positions: the pixel rows' entries (``A`` and ``B``) in CSR order, then the dense node block ``C``
    row-major. Only the pixel rows' products are stored with a position (a node row's product with a node
    column has its place in ``C`` by index: the marginals' pattern at 9 views 0.39 -> 0.17 s); the node
    rows' pixel columns (``B^T``) are never summed. Built and applied by compiled loops
    (``mg_factor.kernels``): on the demo scene's 96k variables their NumPy forms (broadcast pairs, masks,
    ``np.unique``, ``bincount``) took 0.25-0.3 s per pattern and 45 ms per system, the loops 50-90 ms and
    25 ms."""

    def __init__(self, terms: Sequence, n_pix: int, n_nodes: int):
        from mg_factor.kernels import emit_products, product_positions
        self.n_pix, self.n_nodes = n_pix, n_nodes
        self.vars = [np.ascontiguousarray(t.var, np.int64) for t in terms if len(t.weight)]
        # a bound on the pixel rows' products: per row, its pixel variables times all its variables
        total = sum(int(np.sum((v >= 0) & (v < n_pix))) * v.shape[1] for v in self.vars)
        rows, cols = np.empty(total, np.int64), np.empty(total, np.int64)
        self.starts = []                                   # first pixel-row product index of each term
        k = 0
        for v in self.vars:
            self.starts.append(k)
            k = emit_products(v, n_pix, rows, cols, k)
        self.pos, r, c = product_positions(rows[:k], cols[:k], n_pix)
        self.nnz_pix = len(r)
        self.nnz = self.nnz_pix + n_nodes * n_nodes
        self.sel_A = np.flatnonzero(c < n_pix)
        self.sel_B = np.flatnonzero(c >= n_pix)
        ptr = lambda rr: np.r_[0, np.cumsum(np.bincount(rr, minlength=n_pix))]
        self.A_struct = (c[self.sel_A], ptr(r[self.sel_A]))
        self.B_struct = (c[self.sel_B] - n_pix, ptr(r[self.sel_B]))

    def matches(self, terms: Sequence) -> bool:
        v = [t.var for t in terms if len(t.weight)]
        return len(v) == len(self.vars) and all(a.shape == b.shape and np.array_equal(a, b)
                                                for a, b in zip(v, self.vars))


def _whitened(t):
    """(sqrt(w) J, sqrt(w) r) of a ``linear.ResidualTerm``."""
    sw = np.sqrt(t.weight)
    return t.lin.J_theta * sw[:, None, None], t.lin.r * sw[:, None]


def _add_gradient(grad: np.ndarray, t, Jt: np.ndarray, rw: np.ndarray) -> None:
    """grad += J^T W r of term ``t`` from its whitened Jacobian and residual."""
    g = np.einsum("nma,nm->na", Jt, rw)
    has = t.var >= 0
    grad += np.bincount(t.var[has], g[has], minlength=len(grad))


def accumulate(terms: Sequence, n_pix: int, n_nodes: int, pattern: "SystemPattern | None" = None) -> CoupledSystem:
    """Sum J^T W J and J^T W r of ``terms`` (``linear.ResidualTerm``; var indices into [d, c], -1 = none).

    ``pattern``: the :class:`SystemPattern` of these terms' variables (built here when None).

    The first term's products (Stage I, or Stage II in the marginals) are summed on a second thread into a
    matrix of their own, the other terms' on this one, and the two added. The refinement's terms meet only on
    the pixel diagonal, where the others add one product each (the variable's prior), so every entry is the
    same sum in the same order as one run: bit for bit. Refinements alternating with and without it: 1.06x
    at 5 views, 1.04x at 9 (medians of paired runs). Splitting the block inverses and banded factors the
    same way was measured too and left out: 1.05x at 5 views but 0.95-0.98x at 9.
    """
    from mg_factor.kernels import add_products
    n = n_pix + n_nodes
    if pattern is None:
        pattern = SystemPattern(terms, n_pix, n_nodes)
    grad = np.zeros(n)
    h = np.zeros(pattern.nnz)
    f = 0.0
    h_first, first = None, None
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mg-factor-products") as pool:
        for t, var, start in zip((t for t in terms if len(t.weight)), pattern.vars, pattern.starts):
            Jt, rw = _whitened(t)
            f += float(np.sum(rw * rw))
            _add_gradient(grad, t, Jt, rw)
            Jt = np.ascontiguousarray(Jt, np.float64)
            if first is None:
                # no node variable (Stage I, Stage II): its products all sit in the pixel rows, before C
                h_first = np.zeros(pattern.nnz_pix if int(var.max(initial=-1)) < n_pix else pattern.nnz)
                first = pool.submit(add_products, Jt, var, n_pix, pattern.pos, start, h_first, pattern.nnz_pix,
                                    n_nodes)
            else:
                add_products(Jt, var, n_pix, pattern.pos, start, h, pattern.nnz_pix, n_nodes)
        if first is not None:
            first.result()
            h[:len(h_first)] += h_first
    A = sp.csr_matrix((h[pattern.sel_A], *pattern.A_struct), shape=(n_pix, n_pix))
    B = sp.csr_matrix((h[pattern.sel_B], *pattern.B_struct), shape=(n_pix, n_nodes))
    C = h[pattern.nnz_pix:].reshape(n_nodes, n_nodes)
    return CoupledSystem(A, B, C, -grad[:n_pix], -grad[n_pix:], f)


MAX_DENSE_COMPONENT = 64
"""Components up to this many variables are inverted densely in batches; larger ones (real captures: chains
of dense matches form components of 10^4 variables) get a sparse LU (``scipy.sparse.linalg.splu``)."""


def _runs(component: np.ndarray):
    n = len(component)
    starts = np.flatnonzero(np.r_[True, component[1:] != component[:-1]]) if n else np.zeros(0, np.int64)
    return starts, np.diff(np.r_[starts, n])


class BlockPattern:
    """Index arrays of :class:`PixelBlock` for one CSR structure of ``A`` and one ``component`` labelling,
    computed once and reused while the structure is unchanged (every LM iteration of one solve)."""

    def __init__(self, indices: np.ndarray, indptr: np.ndarray, component: np.ndarray,
                 max_small: int = None):
        n = len(indptr) - 1
        self.n = n
        self.indices, self.indptr = indices, indptr
        self.indices64, self.indptr64 = indices.astype(np.int64), indptr.astype(np.int64)
        starts, sizes = _runs(component)
        self.starts, self.sizes = starts.astype(np.int64), sizes.astype(np.int64)
        self.max_small = MAX_DENSE_COMPONENT if max_small is None else int(max_small)
        big = self.sizes > self.max_small
        self.big = list(zip(self.starts[big].tolist(), self.sizes[big].tolist()))
        small = self.sizes <= self.max_small
        sq = np.where(small, self.sizes ** 2, 0)
        self.out_off = np.r_[0, np.cumsum(sq)[:-1]].astype(np.int64) if len(sq) else np.zeros(0, np.int64)
        self.n_out = int(sq.sum())
        # blocks above SMALL_BLOCK go to LAPACK in batches of one size
        self.lapack_groups = [(int(sz), np.flatnonzero(self.sizes == sz))
                              for sz in np.unique(self.sizes[small & (self.sizes > SMALL_BLOCK)])]
        # small_inv in CSR: each small block's rows are its dense rows, i.e. the blocks' row-major inverses
        # concatenated in order are the data array
        e = np.arange(self.n_out)
        blk = np.repeat(np.arange(len(sq)), sq)
        self.inv_indices = starts[blk] + (e - self.out_off[blk]) % np.maximum(sizes[blk], 1)
        self.inv_indptr = np.r_[0, np.cumsum(np.repeat(np.where(small, sizes, 0), sizes))]
        row = np.repeat(np.arange(n), np.diff(indptr))
        diag = np.flatnonzero(row == indices)
        self.diag_pos = diag if len(diag) == n else None

    def matches(self, A: sp.csr_matrix, max_small: int = None) -> bool:
        return ((max_small is None or max_small == self.max_small)
                and A.shape[0] == self.n and len(A.indices) == len(self.indices)
                and np.array_equal(A.indptr, self.indptr) and np.array_equal(A.indices, self.indices))


SMALL_BLOCK = 8
"""Blocks up to this size are inverted entry by entry by a compiled loop; larger ones by LAPACK, whose
batched calls cost about a microsecond per matrix (measured on 10k 2 x 2 blocks: Cholesky, inverse and
product 15 ms by LAPACK, 2 ms entry by entry; crossover at 8 x 8)."""


def spd_inverse_batch(M: np.ndarray):
    """Inverses of a batch of symmetric positive definite matrices ``M`` (b, s, s) by LAPACK's Cholesky:
    (M^-1 (b, s, s), index of the first block that is not positive definite, or None)."""
    b = M.shape[0]
    try:
        Li = np.linalg.inv(np.linalg.cholesky(M))
    except np.linalg.LinAlgError:
        return None, next(i for i in range(b) if np.any(np.linalg.eigvalsh(M[i]) <= 0))
    return np.swapaxes(Li, 1, 2) @ Li, None


class PixelBlock:
    """Solves with the block-diagonal pixel block ``A`` (blocks: contiguous runs of ``component``).

    Small blocks: dense Cholesky inverses (up to ``SMALL_BLOCK`` variables by a compiled loop,
    ``mg_factor.kernels.small_block_inverses``: 10 ms per step on the demo scene, against 30 ms for the NumPy
    batches it replaced; larger ones by LAPACK batches), kept as one sparse matrix ``small_inv`` (zero on the
    rows of large blocks).
    Large blocks: sparse LU each. A block that is not positive definite is a ``DegenerateError`` naming a
    variable. ``pattern``: a :class:`BlockPattern` of ``A``'s structure (built here when None or when it does
    not match).
    ``banded`` (the coupled steps, which need no inverse outside the reduction): every block above
    ``SMALL_BLOCK`` is factored by banded Cholesky (:class:`BandedBlock`) instead of LAPACK inverses and LUs;
    at 9 views 0.45-0.62 s per step against 0.77-0.91 s for block and reduction together, equal to rounding.
    ``inverse_diagonal`` is then not available.
    """

    def __init__(self, A: sp.csr_matrix, component: np.ndarray, describe=None, pattern: "BlockPattern | None" = None,
                 banded: bool = False):
        from mg_factor.kernels import small_block_inverses
        A = A.tocsr()
        if not A.has_sorted_indices:
            A.sort_indices()
        # banded mode: tracks above SMALL_BLOCK by banded Cholesky, the rest by the compiled explicit inverses
        max_small = SMALL_BLOCK if banded else MAX_DENSE_COMPONENT
        if pattern is None or not pattern.matches(A, max_small):
            pattern = BlockPattern(A.indices, A.indptr, component, max_small)
        self.pattern = pattern
        n = A.shape[0]
        self.n = n
        self.big = pattern.big
        self.banded = None
        if banded and pattern.big:
            self.banded = BandedBlock.build(A, np.array([a for a, _ in pattern.big], np.int64),
                                            np.array([b for _, b in pattern.big], np.int64), describe)
            if self.banded is None:                   # too much banded work: the explicit inverses
                pattern = BlockPattern(A.indices, A.indptr, component)
                self.pattern, self.big = pattern, pattern.big
            else:
                self.big = []
        out = np.empty(pattern.n_out)
        status, var = small_block_inverses(pattern.indptr64, pattern.indices64,
                                           np.ascontiguousarray(A.data, np.float64), pattern.starts, pattern.sizes,
                                           SMALL_BLOCK, pattern.max_small, out, pattern.out_off)
        if status == 2:
            raise ValueError(f"PixelBlock: A couples variables of different components (row {var})")
        if status == 1:
            self._singular(int(var), describe)
        for sz, bs in pattern.lapack_groups:
            at = pattern.out_off[bs][:, None] + np.arange(sz * sz)[None, :]
            Minv, bad = spd_inverse_batch(out[at].reshape(len(bs), sz, sz))
            if bad is not None:
                self._singular(int(pattern.starts[bs[bad]]), describe)
            out[at] = Minv.reshape(len(bs), sz * sz)
        self.small_inv = sp.csr_matrix((out, pattern.inv_indices, pattern.inv_indptr), shape=(n, n))
        self.lu = []
        for a, s in self.big:
            blk = A[a:a + s, a:a + s].tocsc()
            try:
                lu = spla.splu(blk)
            except RuntimeError:
                self._singular(a, describe)
            if np.any(lu.U.diagonal() == 0):
                self._singular(a, describe)
            self.lu.append(lu)

    @staticmethod
    def _singular(var: int, describe):
        what = describe(var) if describe else f"variable {var}"
        raise DegenerateError(f"refinement: the linear system is singular (a variable is unconstrained: {what})")

    def inverse_diagonal(self) -> np.ndarray:
        """diag(A^-1) (n,): the small blocks' inverses hold it; a large block's columns come from its LU."""
        if getattr(self, "banded", None) is not None:
            raise ValueError("PixelBlock.inverse_diagonal: not available in banded mode")
        d = self.small_inv.diagonal()
        for (a, s), lu in zip(self.big, self.lu):
            d[a:a + s] = np.diagonal(lu.solve(np.eye(s)))
        return d

    def solve(self, b: np.ndarray) -> np.ndarray:
        """A^-1 b for a vector b (n,)."""
        x = self.small_inv @ b
        for (a, s), lu in zip(self.big, self.lu):
            x[a:a + s] = lu.solve(np.ascontiguousarray(b[a:a + s]))
        if getattr(self, "banded", None) is not None:
            self.banded.solve_rows(b, x)
        return x

    def big_columns(self, B: sp.csr_matrix):
        """Per large block: (row slice, touched node columns, B_c on them (sparse s x k), A_c^-1 B_c dense)."""
        for (a, s), lu in zip(self.big, self.lu):
            Bc = B[a:a + s]
            cols = np.unique(Bc.indices)
            Bc = Bc[:, cols]
            yield slice(a, a + s), cols, Bc, lu.solve(Bc.toarray())


def subtract_in_two_runs(run, work: np.ndarray, S: np.ndarray) -> None:
    """``run(lo, hi, out)`` subtracts items lo .. hi - 1's share from ``out``: split the items into two runs
    of about equal ``work``, the second summed into its own matrix on a second thread (the compiled loops
    release the GIL) and subtracted at the end. Always two runs, so the sums do not depend on the machine's
    core count."""
    n = len(work)
    cum = np.cumsum(work)
    cut = int(np.searchsorted(cum, cum[-1] / 2)) + 1 if n else 0
    if cut >= n:
        run(0, n, S)
        return
    S2 = np.zeros_like(S)
    with ThreadPoolExecutor(max_workers=1) as pool:
        second = pool.submit(run, cut, n, S2)
        run(0, cut, S)
        second.result()
    S += S2


MAX_BANDED_WORK = 2e8
"""Above this many multiply-adds of the banded factorisation (sum of size x bandwidth^2 over the tracks) the
coupled steps keep the explicit block inverses of :class:`PixelBlock` (a pathological ordering)."""


class BandedBlock:
    """Banded Cholesky factors of some tracks of the pixel block (rows ``starts[k] .. + sizes[k]`` of ``A``): the
    tracks are numbered by reverse Cuthill-McKee (``factors.variables``), so each is banded (on the 9-view demo
    scene the median bandwidth of the 9-64 variable tracks is 5, of the longer ones 19, max 95). Compiled
    loops factor them all, solve with them and sum their share of ``B^T A^-1 B`` (``mg_factor.kernels.banded_*``)
    without explicit inverses: at 9 views the LAPACK inverses of the 9-64 variable tracks and one SuperLU per
    longer track took 0.55 s per coupled step, and the reduction through them 0.48 s."""

    def __init__(self, A, starts, sizes, bw, describe=None):
        from mg_factor.kernels import banded_factor
        self.starts, self.sizes, self.bw = starts, sizes, bw
        self.off = np.r_[0, np.cumsum(sizes * (bw + 1))[:-1]].astype(np.int64)
        self.L = np.empty(int(np.sum(sizes * (bw + 1))))
        status, var = banded_factor(A.indptr, A.indices, np.ascontiguousarray(A.data, np.float64), starts, sizes,
                                    bw, self.off, self.L)
        if status:
            PixelBlock._singular(int(var), describe)

    @classmethod
    def build(cls, A: sp.csr_matrix, starts: np.ndarray, sizes: np.ndarray, describe=None) -> "BandedBlock | None":
        """The factors of the tracks (starts, sizes) of the sorted CSR ``A``; None when the banded work (sum of
        size x bandwidth^2) exceeds ``MAX_BANDED_WORK`` (a pathological ordering)."""
        blk = np.repeat(np.arange(len(sizes)), sizes)
        # every track's rows starts[k] .. + sizes[k], in track order
        rows = np.arange(int(np.sum(sizes)), dtype=np.int64) + np.repeat(starts - np.r_[0, np.cumsum(sizes)[:-1]],
                                                                         sizes).astype(np.int64)
        first_col = A.indices[A.indptr[rows]]                      # sorted rows: the leftmost column
        if np.any(first_col < starts[blk]):
            raise ValueError("BandedBlock: A couples variables of different components")
        bw = np.zeros(len(sizes), np.int64)
        np.maximum.at(bw, blk, rows - first_col)
        if float(np.sum(sizes * (bw + 1.0) ** 2)) > MAX_BANDED_WORK:
            return None
        return cls(A, starts, sizes, bw, describe)

    def solve_rows(self, b: np.ndarray, x: np.ndarray) -> None:
        """x[rows of these tracks] = A_track^-1 b[rows of these tracks] (the other rows of x untouched)."""
        from mg_factor.kernels import banded_solve
        banded_solve(self.L, self.starts, self.sizes, self.bw, self.off, np.ascontiguousarray(b, np.float64), x)

    def subtract_bt_ainv_b(self, B: sp.csr_matrix, S: np.ndarray) -> None:
        """S -= B_t^T A_t^-1 B_t summed over these tracks t (S dense, in place).

        In two runs of tracks (:func:`subtract_in_two_runs`): at 9 views 0.28 -> 0.16 s per coupled step."""
        from mg_factor.kernels import banded_subtract_bt_ainv_b
        data = np.ascontiguousarray(B.data, np.float64)

        def run(lo: int, hi: int, out: np.ndarray) -> None:
            banded_subtract_bt_ainv_b(self.L, self.starts[lo:hi], self.sizes[lo:hi], self.bw[lo:hi],
                                      self.off[lo:hi], B.indptr, B.indices, data, out)
        subtract_in_two_runs(run, self.sizes * (self.bw + 4.0), S)


class TrackSolver:
    """Solves with a block-diagonal pixel block when no inverse is needed (no node system: the data-only
    pass): tracks of up to ``SMALL_BLOCK`` variables by the compiled Cholesky inverses of
    :class:`PixelBlock`, all longer tracks by their banded Cholesky (:class:`BandedBlock`; one sparse LU of
    their block-diagonal submatrix when the banded work is over its limit). At 9 views the per-track LAPACK
    inverses and LUs took 0.6-0.8 s per step, one LU of the long tracks 0.25 s."""

    def __init__(self, A: sp.csr_matrix, component: np.ndarray, describe=None):
        A = A.tocsr()
        starts, sizes = _runs(np.asarray(component))
        small = np.repeat(sizes <= SMALL_BLOCK, sizes)
        self.i_small, self.i_big = np.flatnonzero(small), np.flatnonzero(~small)
        self.small = self.lu = None
        if len(self.i_small):
            sub = A[self.i_small][:, self.i_small]
            self.small = PixelBlock(sub, np.asarray(component)[self.i_small],
                                    None if describe is None else (lambda k: describe(int(self.i_small[k]))))
        self.banded = None
        if len(self.i_big):
            sub = A[self.i_big][:, self.i_big]
            big = sizes > SMALL_BLOCK
            self.banded = BandedBlock.build(sub, np.r_[0, np.cumsum(sizes[big])[:-1]].astype(np.int64),
                                            sizes[big].astype(np.int64),
                                            None if describe is None else (lambda k: describe(int(self.i_big[k]))))
        if len(self.i_big) and self.banded is None:
            try:
                self.lu = spla.splu(sub.tocsc())
            except RuntimeError:
                PixelBlock._singular(int(self.i_big[0]), describe)
            if np.any(self.lu.U.diagonal() == 0):
                PixelBlock._singular(int(self.i_big[0]), describe)

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = np.empty(len(b))
        if self.small is not None:
            x[self.i_small] = self.small.solve(b[self.i_small])
        if self.banded is not None:
            xb = np.empty(len(self.i_big))
            self.banded.solve_rows(np.ascontiguousarray(b[self.i_big]), xb)
            x[self.i_big] = xb
        elif self.lu is not None:
            x[self.i_big] = self.lu.solve(np.ascontiguousarray(b[self.i_big]))
        return x


class DiagonalBlock(PixelBlock):
    """A diagonal pixel block (every variable its own block): the inverse is elementwise, ``(1 / sqrt(a))^2``
    as the compiled Cholesky of a 1 x 1 block computes it, so the same bit for bit as :class:`PixelBlock`
    without its per-block index arrays (85 ms for the 96k variables of the demo scene's marginals)."""

    def __init__(self, diag: np.ndarray, describe=None):
        d = np.asarray(diag, np.float64)
        bad = np.flatnonzero(~(d > 0.0))
        if len(bad):
            self._singular(int(bad[0]), describe)
        li = 1.0 / np.sqrt(d)
        n = len(d)
        self.n, self.big, self.lu, self.pattern = n, [], [], None
        self.small_inv = sp.csr_matrix((li * li, np.arange(n), np.arange(n + 1)), shape=(n, n))


def _reduced(system: CoupledSystem, blk: PixelBlock, C: np.ndarray, with_X: bool = True):
    """Schur complement S = C - B^T A^-1 B and the sparse A^-1 B of the small blocks (None unless ``with_X``:
    the steps need only S, which a compiled loop sums from the non-zeros directly, 79 -> ~25 ms per step on
    the demo scene; it equals SciPy's products to rounding, not bit for bit)."""
    if with_X and getattr(blk, "banded", None) is not None:
        raise ValueError("_reduced: A^-1 B of banded tracks is not formed; use a PixelBlock without banded=True")
    if with_X:
        X = (blk.small_inv @ system.B).tocsr()
        S = C - (system.B.T @ X).toarray()
    else:
        from mg_factor.kernels import subtract_bt_ainv_b
        X, B, M = None, system.B.tocsr(), blk.small_inv
        S = np.array(C, np.float64, order="C", copy=True)
        m_data, b_data = np.ascontiguousarray(M.data, np.float64), np.ascontiguousarray(B.data, np.float64)
        # in two runs of pixel rows (subtract_in_two_runs), work ~ the row's non-zeros of M times B's
        subtract_in_two_runs(lambda lo, hi, out: subtract_bt_ainv_b(M.indptr, M.indices, m_data, B.indptr,
                                                                    B.indices, b_data, out, lo, hi),
                             np.diff(M.indptr) * (np.diff(B.indptr) + 1.0), S)
        if getattr(blk, "banded", None) is not None:
            blk.banded.subtract_bt_ainv_b(B, S)
    for _, cols, Bc, Xc in blk.big_columns(system.B):
        S[np.ix_(cols, cols)] -= Bc.T @ Xc
    return 0.5 * (S + S.T), X


def _node_graph(S: np.ndarray, rhs: np.ndarray, dim: Optional[int]) -> tuple[gtsam.GaussianFactorGraph, int, int]:
    """HessianFactors of the dense node system over keys of ``dim`` nodes (the last key padded), or one
    HessianFactor on a single key of all nodes (``dim`` None): (graph, number of keys, nodes per key)."""
    m = len(rhs)
    graph = gtsam.GaussianFactorGraph()
    if dim is None or dim >= m:
        graph.add(gtsam.HessianFactor(0, np.ascontiguousarray(S), np.ascontiguousarray(rhs), 0.0))
        return graph, 1, m
    K = -(-m // dim)
    Sp = np.eye(K * dim)
    Sp[:m, :m] = S
    rp = np.zeros(K * dim)
    rp[:m] = rhs
    z = np.zeros(dim)
    zz = np.zeros((dim, dim))
    for k in range(K):
        sk = slice(k * dim, (k + 1) * dim)
        graph.add(gtsam.HessianFactor(k, Sp[sk, sk], rp[sk], 0.0))
        for l in range(k + 1, K):
            sl = slice(l * dim, (l + 1) * dim)
            if np.any(Sp[sk, sl]):
                graph.add(gtsam.HessianFactor(k, l, zz, Sp[sk, sl], z, zz, z, 0.0))
    return graph, K, dim


def _eliminate(graph, K: int):
    o = gtsam.Ordering()
    for k in range(K):
        o.push_back(k)
    try:
        return graph.eliminateSequential(o)
    except RuntimeError as exc:
        raise DegenerateError("refinement: the correction-field system is singular ("
                              f"{str(exc).splitlines()[0]})") from exc


@dataclass
class StepFactors:
    """The factors of one damped coupled system, kept by :func:`solve` for further right-hand sides: the pixel
    block's factors, ``B``, and a solve with the node system ``S`` (GTSAM's Bayes net: ``R^-T`` then ``R^-1``
    by back-substitution, 1 ms at 9 views against ~70 ms to eliminate ``S`` again)."""

    blk: "PixelBlock"
    B: sp.csr_matrix
    node_solve: Callable[[np.ndarray], np.ndarray]

    def solve(self, g_d: np.ndarray, g_c: np.ndarray):
        """(dd, dc) with this system's matrix and the right-hand side (g_d, g_c)."""
        y = self.blk.solve(g_d)
        dc = self.node_solve(g_c - self.B.T @ y)
        return self.blk.solve(g_d - self.B @ dc), dc


@dataclass
class PatternCache:
    """Sparsity patterns reused across the LM iterations of one coupled solve (the terms' variables and
    so the structure of ``A`` do not change between iterations), and the last step's factors
    (``last_step``, set by :func:`solve`)."""

    system: "SystemPattern | None" = None
    block: "BlockPattern | None" = None
    last_step: "StepFactors | None" = None

    def system_pattern(self, terms: Sequence, n_pix: int, n_nodes: int) -> SystemPattern:
        if self.system is None or not self.system.matches(terms):
            self.system = SystemPattern(terms, n_pix, n_nodes)
        return self.system


def _damped_pixel_block(A: sp.csr_matrix, new_diag: np.ndarray, pattern: "BlockPattern | None") -> sp.csr_matrix:
    A = A.copy()
    if pattern is not None and pattern.diag_pos is not None and pattern.matches(A):
        A.data[pattern.diag_pos] = new_diag
    else:
        A.setdiag(new_diag)
    return A


NODE_KEY_DIM = 32
"""Field nodes per GTSAM key of the marginals' node system. Fewer, larger keys cut the Python-side factor
construction (one HessianFactor per non-zero key pair) and GTSAM's per-key overhead: measured on an 850-node
system (5 views), factor construction plus elimination took 110 ms at 32 nodes per key against 260 ms at 16.
That system couples the nodes of one view only (Stage II's terms are unary in the depths), so its keys stay
small: one key of all nodes took 0.63-0.78 s against 0.13-0.21 s for the marginals at 9 views."""

STEP_KEY_DIM: Optional[int] = None
"""Field nodes per GTSAM key of the coupled steps' node system; None: one key of all nodes, whose elimination
is one dense Cholesky inside GTSAM. Stage I's tracks couple the nodes of every view, so that system is dense
after the reduction; factor construction plus elimination plus solve, CPU medians on captured systems:
850 nodes (5 views) 49 / 43 / 35 ms at 32 / 128 nodes per key / one key, 1530 nodes (9 views) 309 / 189 /
189 ms."""


SOLVERS = ("gtsam", "scipy")
"""'gtsam' (the product path): depths eliminated in closed form, GTSAM eliminates the node system.
'scipy' (benchmark reference): the same reduction, SciPy's dense Cholesky for the node system. SuperLU on
the whole coupled system, without the reduction, did not finish one step in 9 minutes on the demo scene
(every field node couples hundreds of depths: the factor fills in)."""


def solve(system: CoupledSystem, component: np.ndarray, lam_d, lam_c, dim: Optional[int] = STEP_KEY_DIM, describe=None,
          min_diag: float = 1e-12, cache: "PatternCache | None" = None, solver: str = "gtsam"):
    """Levenberg-Marquardt step (H_kk += lam (H_kk + min_diag) + min_diag): (dd (n_pix,), dc (n_nodes,)).
    ``cache``: patterns kept between the calls of one LM solve (optional). ``solver``: see ``SOLVERS``."""
    if solver not in SOLVERS:
        raise ValueError(f"node_schur.solve: solver {solver!r}, expected one of {SOLVERS}")
    dA = system.A.diagonal()
    if np.any(dA <= 0):
        i = int(np.flatnonzero(dA <= 0)[0])
        raise DegenerateError(f"refinement: a variable without information (no factor with a non-zero weight "
                              f"sees it): {describe(i) if describe else i}")
    cache = cache if cache is not None else PatternCache()
    A = _damped_pixel_block(system.A, dA + np.asarray(lam_d) * (dA + min_diag) + min_diag, cache.block)
    C = system.C.copy()
    dC = np.diag(C).copy()
    C[np.diag_indices_from(C)] = dC + lam_c * (dC + min_diag) + min_diag
    blk = PixelBlock(A, component, describe, cache.block, banded=True)
    cache.block = blk.pattern
    S, _ = _reduced(system, blk, C, with_X=False)
    y = blk.solve(system.g_d)                                   # A^-1 g_d
    rhs = system.g_c - system.B.T @ y
    if solver == "scipy":
        cho = scipy.linalg.cho_factor(S)
        dc = scipy.linalg.cho_solve(cho, rhs)
        node_solve = lambda b: scipy.linalg.cho_solve(cho, b)          # noqa: E731
    else:
        graph, K, kd = _node_graph(S, rhs, dim)
        bn = _eliminate(graph, K)
        dc = bn.optimize().vector(list(range(K))).ravel()[:len(rhs)]
        node_solve = lambda b: _bayes_net_solve(bn, b, K, kd)            # noqa: E731
    dd = blk.solve(system.g_d - system.B @ dc)
    cache.last_step = StepFactors(blk, system.B, node_solve)
    return dd, dc


def _bayes_net_solve(bn: gtsam.GaussianBayesNet, b: np.ndarray, K: int, dim: int) -> np.ndarray:
    """S^-1 b from the Bayes net of S = R^T R over keys 0..K-1 of ``dim`` entries (b zero-padded)."""
    bp = np.zeros(K * dim)
    bp[:len(b)] = b
    vv = gtsam.VectorValues()
    for k in range(K):
        vv.insert(k, bp[k * dim:(k + 1) * dim])
    x = bn.backSubstitute(bn.backSubstituteTranspose(vv))
    return x.vector(list(range(K))).ravel()[:len(b)]


def gradient(terms: Sequence, n_pix: int, n_nodes: int):
    """-J^T W r of ``terms`` split as (g_d (n_pix,), g_c (n_nodes,)): the right-hand side of
    :func:`accumulate` without the Hessian."""
    grad = np.zeros(n_pix + n_nodes)
    for t in terms:
        if len(t.weight):
            _add_gradient(grad, t, *_whitened(t))
    return -grad[:n_pix], -grad[n_pix:]


def _row_quadratic_forms(X: sp.csr_matrix, Sig: np.ndarray) -> np.ndarray:
    """x_i^T Sig x_i for every row x_i of the sparse X, over its non-zeros only (a few nodes per row, against
    the full node count of a dense ``X @ Sig``): a compiled loop (``kernels.row_quadratic_forms``)."""
    from mg_factor.kernels import row_quadratic_forms
    X = X.tocsr()
    out = np.zeros(X.shape[0])
    row_quadratic_forms(X.indptr, X.indices, np.ascontiguousarray(X.data, np.float64),
                        np.ascontiguousarray(Sig, np.float64), out)
    return out


def marginals(system: CoupledSystem, component: np.ndarray, dim: Optional[int] = NODE_KEY_DIM,
              min_diag: float = 1e-12):
    """Marginal variances of the depths (n_pix,) and the node covariance Sigma_cc (n_nodes, n_nodes) of the
    undamped system (unit variance factor). Sigma_cc comes from GTSAM's Bayes net of the node system; diag(A^-1)
    from the pixel block's closed-form inverses, the same the steps use (``PixelBlock.inverse_diagonal``; GTSAM's
    elimination and selected inversion of the pixel block gave the same diagonal bit for bit on the demo scene, in
    175-210 ms against 25 ms)."""
    from mg_factor.uncertainty import _selected_inverse
    from mg_factor.factors.linear import KeyLayout
    A = system.A.copy()
    A.setdiag(A.diagonal() + min_diag)
    n = A.shape[0]
    if A.nnz == n and np.array_equal(A.indptr, np.arange(n + 1)) and np.array_equal(A.indices, np.arange(n)):
        # Stage II's halves and the prior are unary in the depths, so A is diagonal: every variable is its own
        # block (the track components would put 2,500 variables in one sparse LU at 9 views)
        blk = DiagonalBlock(A.data)
    else:
        blk = PixelBlock(A, component)
    C = system.C + min_diag * np.eye(len(system.C))
    S, X = _reduced(system, blk, C)
    m = len(S)
    graph, K, dim = _node_graph(S, np.zeros(m), dim)
    bn = _eliminate(graph, K)
    diag, cov, _ = _selected_inverse(bn, KeyLayout(K * dim, dim))
    Sig = np.zeros((K * dim, K * dim))
    for k in range(K):
        Sig[k * dim:(k + 1) * dim, k * dim:(k + 1) * dim] = diag[k]
    for (a, b), blk_ in cov.items():
        if a != b and a < K and b < K:
            Sig[a * dim:(a + 1) * dim, b * dim:(b + 1) * dim] = blk_
            Sig[b * dim:(b + 1) * dim, a * dim:(a + 1) * dim] = blk_.T
    Sig = Sig[:m, :m]
    var_d = blk.inverse_diagonal()
    var_d += _row_quadratic_forms(X, Sig)
    for sl, cols, _, Xc in blk.big_columns(system.B):
        var_d[sl] += np.einsum("ik,ik->i", Xc @ Sig[np.ix_(cols, cols)], Xc)
    return var_d, Sig
