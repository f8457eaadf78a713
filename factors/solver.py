"""The refinement graph and its Levenberg-Marquardt loop (fast path: bulk numpy linearisation, GTSAM solve).

:class:`RefinementGraph` holds the deduplicated correspondences, the depth variables (``factors.variables``)
and the poses, and evaluates the Stage I / Stage II objectives of paper §III-C:

    L_3D = sum_k Q_k rho_{delta_3d}(|| T_i(z_a d_a) - T_j(z_b d_b) ||)                         (eq. 9)
    L_2D = sum_k Q_k [rho_{delta_2d}(||x^_{a->b} - x_b||) + rho_{delta_2d}(||x^_{b->a} - x_a||)]  (eq. 12)

plus, when poses are free, GTSAM ``PriorFactorPose3`` terms, and in superpixel mode a weak Gaussian prior
on each log-scale. :func:`levenberg_marquardt` minimises one of them. Every iteration linearises all terms
in bulk, hands the Gauss-Newton system to GTSAM (``factors.linear``), which eliminates it, and takes the
step. Without free poses the problem splits into independent groups (per-pixel Stage I: the tracks;
Stage II: every variable alone, since each half-residual sees one depth), so step acceptance and the LM
damping are per group: a group whose cost went up keeps its old values and a larger damping, the others
move on, and converged groups stop changing.

With free poses there is one group, and Stage II is a bundle adjustment whose data term is blind to a
global similarity (rigid motion, and in per-pixel mode scale: depths and camera positions scaled together);
only the pose priors fix those 7 directions. Three things keep that path right and fast:
* each Gauss-Newton step eliminates the depths onto the poses in closed form (``linear.solve_pose_schur``);
* after each accepted step :meth:`RefinementGraph.align_gauge` moves the solution along the similarity to the
  point the priors prefer (damping would otherwise let it drift for many iterations: the gauge's only
  curvature is the priors', tiny next to the data's);
* once the pose step is below ``LMSettings.pose_freeze_tol`` prior sigmas, the poses are held and the depths'
  Huber tail finishes on the per-variable fixed-pose path.
"""
from __future__ import annotations

import time
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np
import scipy.sparse as sp

from mg_factor.factors import linear, node_schur
from mg_factor.factors.consistency import Linearized, stage1_linearize, stage1_residual, stage2_linearize
from mg_factor.factors.linear import KeyLayout, ResidualTerm
from mg_factor.factors.robust import KERNELS, huber_loss, huber_weight

BEHIND_CAMERA_PX = 1e4
"""A Stage II half whose point falls behind the target camera is charged as this reprojection error (px)."""


@dataclass
class StageReport:
    """What one stage did: iterations, costs, convergence, timings."""

    iterations: int = 0
    cost_initial: float = float("nan")
    cost_final: float = float("nan")
    converged_share: float = float("nan")
    seconds: float = 0.0
    seconds_linear_solve: float = 0.0
    n_factors_gtsam: int = 0
    held_without_information: int = 0
    """Data-only graph: most variables held in one iteration because no factor with non-zero weight saw them."""
    chord_steps: int = 0
    """Iterations with an accepted step on the last factored system (``LMSettings.chord_steps``): the coupled
    graph's one group, or some of the data-only graph's track groups."""

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class RefinementGraph:
    """Correspondences + variables + poses; evaluates and linearises the two stage objectives.

    Args:
        scene: the views (intrinsics; poses are taken from ``T_world_cam``).
        obs: deduplicated correspondences (``factors.variables.Observations``).
        variables: ``PixelVariables`` or ``SuperpixelVariables``.
        delta_3d_m, delta_2d_px: Huber thresholds.
        pose_sigma: None (poses fixed) or (rotation rad, translation m) prior sigmas.
        log_scale_prior_sigma: sigma of the zero-mean prior on superpixel log-scales (None = none).
        key_dim: scalar variables per GTSAM key (per-pixel mode); superpixel uses 1 and COLAMD.
    """

    def __init__(self, scene, obs, variables, delta_3d_m: float, delta_2d_px: float,
                 pose_sigma: Optional[tuple] = None, log_scale_prior_sigma: Optional[float] = None,
                 key_dim: int = 16, kernel_3d: str = "huber"):
        self.scene, self.obs, self.vars = scene, obs, variables
        if kernel_3d not in KERNELS:
            raise ValueError(f"RefinementGraph: kernel_3d {kernel_3d!r} is not one of {sorted(KERNELS)}")
        self.kernel_3d = kernel_3d
        """Robust kernel of the Stage I 3D-consistency factors (``factors.robust.KERNELS``; default Huber)."""
        self.delta_3d, self.delta_2d = float(delta_3d_m), float(delta_2d_px)
        self.K = [v.K for v in scene.views]
        self.poses0 = [v.T_world_cam.copy() for v in scene.views]
        self.free_poses = pose_sigma is not None
        self.pose_sigma = pose_sigma
        self.prior_sigma = log_scale_prior_sigma if variables.log_scale else None
        self.depth_prior = None
        """Per-pixel mode: ``factors.prior.LogDepthPrior`` or, with coupling, ``factors.coupling.CoupledLogDepthPrior``
        (set by :meth:`with_depth_prior` / :meth:`with_coupling`), else None."""
        self._jac_cache: dict = {}
        """Stage I Jacobians per view pair (``_stage1_jacobian``), shared by the graphs derived from this one."""
        self._patterns: dict = {}
        """Sparsity patterns of the coupled systems per stage (``coupled_pattern``), shared the same way."""
        self.coupling = None
        """Per-pixel mode with coupling within a view: ``factors.coupling.CorrectionGrid`` (its nodes follow the
        per-pixel variables in the state vector), else None."""
        N = len(scene) if self.free_poses else 0
        if variables.log_scale:
            self.layout = KeyLayout(variables.n_vars, 1, N, colamd=True)
        else:
            # natural order is fill-free for small tracks; a large (banded) component needs COLAMD
            self.layout = KeyLayout(variables.n_vars, int(key_dim), N, colamd=variables.max_component > 2 * key_dim)
        if self.free_poses:
            rot, trans = pose_sigma
            self.pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3, float))

    # ------------------------------------------------------------------ endpoints
    def _z(self, theta, ia, ib):
        v = self.vars
        if v.log_scale:
            za, dza = v.depth(theta, v.var_a[ia], v.z0_a[ia])
            zb, dzb = v.depth(theta, v.var_b[ib], v.z0_b[ib])
        else:
            za, dza = v.depth(theta, v.var_a[ia], v.off_a[ia])
            zb, dzb = v.depth(theta, v.var_b[ib], v.off_b[ib])
        return za, dza, zb, dzb

    def _pair_rows(self, rows):
        """Per view pair k: (k, i, j, rows of obs) restricted to the boolean mask ``rows`` (M,): the pair's
        slice when every row of it is kept (the gathers are then views), else an index array."""
        out = []
        for k, (i, j, sl) in enumerate(self.obs.pairs):
            if rows is None or rows[sl].all():
                if sl.stop > sl.start:
                    out.append((k, i, j, sl))
                continue
            idx = sl.start + np.flatnonzero(rows[sl])
            if len(idx):
                out.append((k, i, j, idx))
        return out

    @staticmethod
    def _row_index(parts) -> np.ndarray:
        if not parts:
            return np.zeros(0, np.int64)
        return np.concatenate([np.arange(p[3].start, p[3].stop) if isinstance(p[3], slice) else p[3] for p in parts])

    def _stage1_jacobian(self, k: int, i: int, j: int, ix, poses) -> np.ndarray:
        """d r / d theta of pair k's Stage I rows ``ix``. With fixed poses and per-pixel variables it does not
        depend on theta (the residual is linear in the depths), so it is computed once per pair, with
        ``stage1_linearize``'s expression, and reused by every iteration while the poses are the same. A row
        of the whole pair's product can differ from the same row of a product over a subset of rows in the
        last bit (measured: 289 of 86,585 estimates 1 ulp apart on the mixed family, seed 0)."""
        o = self.obs
        sl = o.pairs[k][2]
        hit = self._jac_cache.get(k)
        if hit is None or not (np.array_equal(hit[0], poses[i]) and np.array_equal(hit[1], poses[j])):
            _, dza, _, dzb = self._z(self.vars.theta0, sl, sl)         # d z / d theta: theta-free
            Jt = np.empty((sl.stop - sl.start, 3, 2))
            Jt[:, :, 0] = (o.ray_a[sl] @ poses[i][:3, :3].T) * dza[:, None]
            Jt[:, :, 1] = -(o.ray_b[sl] @ poses[j][:3, :3].T) * dzb[:, None]
            hit = self._jac_cache[k] = (np.array(poses[i]), np.array(poses[j]), Jt)
        return hit[2] if isinstance(ix, slice) else hit[2][ix - sl.start]

    # ------------------------------------------------------------------ Stage I
    def stage1(self, theta, poses, jac: bool = True, rows: Optional[np.ndarray] = None):
        """Stage I over correspondences ``rows`` (bool mask (M,), None = all):
        (ResidualTerm, cost per row, 3D distance per row in metres)."""
        o, V = self.obs, self.vars
        parts = self._pair_rows(rows)
        idx = self._row_index(parts)
        n = len(idx)
        r = np.empty((n, 3)); Jt = np.empty((n, 3, 2))
        Jp = np.empty((n, 3, 2, 6)) if (jac and self.free_poses) else None
        reuse = not self.free_poses and not V.log_scale     # the Jacobian is constant (``_stage1_jacobian``)
        za_all = np.empty(n); zb_all = np.empty(n)
        k = 0
        for kp, i, j, ix in parts:
            za, dza, zb, dzb = self._z(theta, ix, ix)
            s = slice(k, k + len(za))
            if reuse:
                r[s] = stage1_residual(za, o.ray_a[ix], poses[i], zb, o.ray_b[ix], poses[j])
                if jac:
                    Jt[s] = self._stage1_jacobian(kp, i, j, ix, poses)
            else:
                lin = stage1_linearize(za, dza, o.ray_a[ix], poses[i], zb, dzb, o.ray_b[ix], poses[j],
                                       with_pose=Jp is not None)
                r[s], Jt[s] = lin.r, lin.J_theta
                if Jp is not None:
                    Jp[s] = lin.J_pose
            za_all[s], zb_all[s] = za, zb
            k += len(za)
        e = np.linalg.norm(r, axis=1)
        q = o.q[idx]
        bad = (za_all <= 0) | (zb_all <= 0)
        loss, weight = KERNELS[self.kernel_3d]
        cost = q * loss(e, self.delta_3d)
        cost[bad] = q[bad] * loss(np.full(bad.sum(), 1e3), self.delta_3d)
        w = q * weight(e, self.delta_3d)
        w[bad] = 0.0
        term = ResidualTerm(Linearized(r, Jt, Jp), w, np.stack([V.var_a[idx], V.var_b[idx]], 1),
                            np.stack([o.view_a[idx], o.view_b[idx]], 1) if Jp is not None else None)
        return term, cost, e

    # ------------------------------------------------------------------ Stage II
    def stage2(self, theta, poses, jac: bool = True, rows: Optional[np.ndarray] = None):
        """Stage II over half-residuals ``rows`` (bool mask (2M,): a->b halves, then b->a; None = all):
        (ResidualTerm, cost per half, reprojection error per half in pixels)."""
        o, V = self.obs, self.vars
        M = len(o)
        ra = None if rows is None else rows[:M]
        rb = None if rows is None else rows[M:]
        chunks = []
        for direction, rr in ((0, ra), (1, rb)):
            for _, i, j, ix in self._pair_rows(rr):
                chunks.append((direction, i, j, ix))
        n = sum((c[3].stop - c[3].start) if isinstance(c[3], slice) else len(c[3]) for c in chunks)
        r = np.empty((n, 2)); Jt = np.empty((n, 2, 1)) if jac else None; zt = np.empty(n); zs = np.empty(n)
        Jp = np.empty((n, 2, 2, 6)) if (jac and self.free_poses) else None
        var = np.empty(n, np.int64); q = np.empty(n); pose = np.empty((n, 2), np.int64)
        k = 0
        for direction, i, j, ix in chunks:
            za, dza, zb, dzb = self._z(theta, ix, ix)
            if direction == 0:
                s_, t_, z, dz, d, x, vv = i, j, za, dza, o.ray_a[ix], o.uv_b[ix], V.var_a[ix]
            else:
                s_, t_, z, dz, d, x, vv = j, i, zb, dzb, o.ray_b[ix], o.uv_a[ix], V.var_b[ix]
            lin, zt_ = stage2_linearize(z, dz, d, poses[s_], self.K[t_], poses[t_], x, with_pose=Jp is not None,
                                        jac=jac)
            sl = slice(k, k + len(z))
            r[sl], zt[sl], zs[sl], var[sl], q[sl] = lin.r, zt_, z, vv, o.q[ix]
            if jac:
                Jt[sl] = lin.J_theta
            pose[sl] = (s_, t_)
            if Jp is not None:
                Jp[sl] = lin.J_pose
            k += len(z)
        e = np.linalg.norm(r, axis=1)
        bad = (zt <= 1e-6) | (zs <= 0)
        e[bad] = BEHIND_CAMERA_PX
        cost = q * huber_loss(e, self.delta_2d)
        w = q * huber_weight(e, self.delta_2d)
        w[bad] = 0.0
        r[bad] = 0.0
        term = ResidualTerm(Linearized(r, Jt, Jp), w, var[:, None], pose if Jp is not None else None)
        return term, cost, e

    def stage2_order(self, values_halves: np.ndarray) -> np.ndarray:
        """Identity helper: stage2(rows=None) returns halves in [a->b by pair, b->a by pair] order, which is
        the obs order because obs rows are sorted by pair."""
        return values_halves

    # ------------------------------------------------------------------ priors
    @property
    def has_prior(self) -> bool:
        """Whether every variable carries a unary term (superpixel log-scale prior or the log-depth prior)."""
        return self.prior_sigma is not None or self.depth_prior is not None

    def with_depth_prior(self, prior) -> "RefinementGraph":
        """The same graph with the per-pixel log-depth prior ``prior`` (``factors.prior.LogDepthPrior``)."""
        g = RefinementGraph(self.scene, self.obs, self.vars, self.delta_3d, self.delta_2d, self.pose_sigma,
                            self.prior_sigma, self.layout.dim, self.kernel_3d)
        g.depth_prior, g._jac_cache, g._patterns = prior, self._jac_cache, self._patterns
        return g

    def with_coupling(self, grid, prior) -> "RefinementGraph":
        """The same graph with a per-view correction field ``grid`` (``factors.coupling.CorrectionGrid``) and
        the coupled log-depth prior ``prior`` (``CoupledLogDepthPrior``); poses must be fixed."""
        if self.free_poses:
            raise ValueError("with_coupling: the correction field is for fixed poses")
        g = RefinementGraph(self.scene, self.obs, self.vars, self.delta_3d, self.delta_2d, None,
                            self.prior_sigma, self.layout.dim, self.kernel_3d)
        g.depth_prior, g.coupling, g._jac_cache, g._patterns = prior, grid, self._jac_cache, self._patterns
        g.layout = KeyLayout(self.vars.n_vars + grid.n_nodes, self.layout.dim, 0, colamd=True)
        return g

    def _pattern_key(self, stage: int) -> tuple:
        c = self.coupling
        return stage, c.n_views, c.shape, c.offset

    def coupled_pattern(self, stage: int, poses) -> node_schur.SystemPattern:
        """Sparsity pattern of this coupled graph's Stage ``stage`` system (``node_schur.SystemPattern``: the
        coupled LM steps use Stage I's, the marginals Stage II's). It depends only on which variables the terms
        touch, not on theta, the prior's sigma or the stage's scale, so it is built once and shared by the
        graphs derived from one graph with the same field grid (``prepare_pattern`` builds it ahead)."""
        key = self._pattern_key(stage)
        hit = self._patterns.get(key)
        if hit is None:
            hit = self._patterns[key] = _build_pattern(self, stage, poses)
        return hit.result() if isinstance(hit, Future) else hit

    def prepare_pattern(self, stage: int, poses, executor: Executor) -> None:
        """Start building :meth:`coupled_pattern` on ``executor`` (reads the graph only)."""
        self._patterns[self._pattern_key(stage)] = executor.submit(_build_pattern, self, stage, poses)

    @property
    def n_state(self) -> int:
        """Length of the state vector: per-pixel (or region) variables, then the correction-field nodes."""
        return self.vars.n_vars + (self.coupling.n_nodes if self.coupling is not None else 0)

    def pack_components(self) -> np.ndarray:
        """Component label of every state entry for key packing (contiguous labels; one component when the
        correction field couples everything within and across views)."""
        if self.coupling is not None:
            # tracks as before, then one label per node row (rows stay inside keys where they fit)
            c = self.coupling
            rows = np.arange(c.n_nodes) // c.shape.nx
            return np.r_[self.vars.component, int(self.vars.component.max(initial=-1)) + 1 + rows]
        return self.vars.component if not self.vars.log_scale else np.arange(self.vars.n_vars)

    def pack(self, state_index: np.ndarray):
        """Key slots of the state entries ``state_index`` (sorted): (slot of each, number of slots, number of
        trailing keys that hold correction-field nodes). Per-pixel variables are packed by track
        (``linear.pack``); the nodes follow in keys of their own, one node row per key where it fits, so the
        ordering can put them last."""
        comp = self.pack_components()[state_index]
        if self.coupling is None:
            return (*linear.pack(comp, self.layout.dim), 0)
        is_node = state_index >= self.vars.n_vars
        D = self.layout.dim
        s_pix, n_pix = linear.pack(comp[~is_node], D)
        s_node, n_node = linear.pack(comp[is_node], D)
        slot = np.empty(len(state_index), np.int64)
        slot[~is_node], slot[is_node] = s_pix, s_node + n_pix
        return slot, n_pix + n_node, n_node // D

    def describe_var(self, index: int) -> str:
        if self.coupling is not None and index >= self.vars.n_vars:
            return self.coupling.describe(index)
        return self.vars.describe(index)

    def prior_terms(self, theta, jac: bool = True):
        """Unary (and, with coupling, field) terms: (list of ResidualTerms, cost per entry, owner variable
        of each cost entry). The first term, when present, is the per-variable prior (one row per variable)."""
        n = self.vars.n_vars
        if self.coupling is not None:
            term, cost = self.depth_prior.term(theta, jac)
            fterms, fcost, fown = self.coupling.terms(theta, self.depth_prior.scale, jac)
            return [term, *fterms], np.r_[cost, fcost], np.r_[np.arange(n), fown]
        if self.depth_prior is not None:
            r, J, w, cost = self.depth_prior.linearize(theta, jac)
            Jt = J.reshape(n, 1, 1) if jac else None
            return [ResidualTerm(Linearized(r[:, None], Jt), w, np.arange(n)[:, None])], cost, np.arange(n)
        if self.prior_sigma is None:
            return [], np.zeros(0), np.zeros(0, np.int64)
        s = self.prior_sigma
        r = (theta / s)[:, None]
        term = ResidualTerm(Linearized(r, np.full((n, 1, 1), 1.0 / s)), np.ones(n), np.arange(n)[:, None])
        return [term], 0.5 * r[:, 0] ** 2, np.arange(n)

    def pose_priors(self, poses):
        """Linearised GTSAM PriorFactorPose3 terms (JacobianFactors) and their total cost."""
        if not self.free_poses:
            return [], 0.0
        vals = gtsam.Values()
        facs = []
        for v, (T0, T) in enumerate(zip(self.poses0, poses)):
            key = self.layout.pose_key(v)
            vals.insert(key, gtsam.Pose3(T))
            facs.append(gtsam.PriorFactorPose3(key, gtsam.Pose3(T0), self.pose_noise))
        cost = sum(f.error(vals) for f in facs)
        return [f.linearize(vals) for f in facs], float(cost)

    @property
    def pose_sigma_vector(self) -> np.ndarray:
        """(6,) prior sigmas in GTSAM's Pose3 tangent order (omega, v): rad x 3, m x 3."""
        return np.array([self.pose_sigma[0]] * 3 + [self.pose_sigma[1]] * 3, float)

    def with_fixed_poses(self) -> "RefinementGraph":
        """The same correspondences and variables with the poses held (no pose keys, no priors)."""
        g = RefinementGraph(self.scene, self.obs, self.vars, self.delta_3d, self.delta_2d, None,
                            self.prior_sigma, self.layout.dim, self.kernel_3d)
        g.depth_prior, g._jac_cache, g._patterns = self.depth_prior, self._jac_cache, self._patterns
        return g

    def _prior_residuals(self, poses, views) -> np.ndarray:
        """Whitened PriorFactorPose3 errors Log(T0^-1 T) / sigma of ``views`` (their ``poses``), flat (6 n,)."""
        sig = self.pose_sigma_vector
        return np.concatenate([gtsam.Pose3(self.poses0[v]).localCoordinates(gtsam.Pose3(T)) / sig
                               for v, T in zip(views, poses)])

    def view_groups(self) -> list[list[int]]:
        """Views linked by correspondences (each group has its own gauge); a view without any is its own."""
        n = len(self.scene)
        parent = list(range(n))

        def find(a):
            while parent[a] != a:
                parent[a] = parent[parent[a]]
                a = parent[a]
            return a
        for i, j, _ in self.obs.pairs:
            parent[find(i)] = find(j)
        groups: dict = {}
        for v in range(n):
            groups.setdefault(find(v), []).append(v)
        return list(groups.values())

    def align_gauge(self, theta, poses, stage: int, iterations: int = 5):
        """Move (theta, poses) along the data term's gauge orbit to the point the pose priors prefer.

        Stage II's reprojection errors do not change when a group of linked views is moved rigidly (z-depths
        are in the camera frame) nor, in per-pixel mode, when its depths and camera positions are scaled
        together (``z = theta (1 + off)`` scales with theta). Only the pose priors see these 7 directions per
        group (6 in superpixel mode, whose log-scale prior pins the scale), which Levenberg-Marquardt resolves
        slowly: their curvature is the priors' alone and the damping on the data's much larger curvature
        swamps it. This solves the small prior-only problem for each group's similarity (omega, t, log s)
        by Gauss-Newton on 7 parameters; the Stage II cost is unchanged and the prior cost can only drop.
        Returns (theta, poses, total prior cost after), or (theta, poses, None) when not applicable.
        """
        if not self.free_poses or stage != 2:
            return theta, poses, None
        with_scale = not self.vars.log_scale and self.depth_prior is None   # a unary prior pins the scale
        k = 7 if with_scale else 6
        theta = np.array(theta, float, copy=True)
        poses = [np.asarray(T, float).copy() for T in poses]

        def apply(x, P):
            R = gtsam.Rot3.Expmap(x[:3]).matrix()
            sc = float(np.exp(x[6])) if with_scale else 1.0
            out = []
            for T in P:
                T2 = np.eye(4)
                T2[:3, :3] = R @ T[:3, :3]
                T2[:3, 3] = sc * (R @ T[:3, 3]) + x[3:6]
                out.append(T2)
            return out, sc

        for views in self.view_groups():
            base = [poses[v] for v in views]
            x = np.zeros(7)
            r = r0 = self._prior_residuals(base, views)
            for _ in range(iterations):
                J = np.empty((len(r), k))
                for c in range(k):
                    dx = np.zeros(7)
                    dx[c] = 1e-7
                    J[:, c] = (self._prior_residuals(apply(x + dx, base)[0], views) - r) / 1e-7
                step = np.linalg.lstsq(J, -r, rcond=None)[0]
                x[:k] += step
                r = self._prior_residuals(apply(x, base)[0], views)
                if np.abs(step).max() < 1e-10:
                    break
            if not r @ r < r0 @ r0:
                continue
            moved, sc = apply(x, base)
            for v, T in zip(views, moved):
                poses[v] = T
            if with_scale and sc != 1.0:
                sel = np.isin(self.vars.view_of_var, views)
                theta[sel] *= sc
        r = self._prior_residuals(poses, range(len(poses)))
        return theta, poses, 0.5 * float(r @ r)

    def retract_poses(self, poses, dp):
        if not self.free_poses:
            return poses
        return [gtsam.Pose3(T).retract(d).matrix() for T, d in zip(poses, dp)]

    def describe_key(self, msg: str) -> str:
        import re
        m = re.search(r"variable.*?(\d+)", msg)
        if m:
            k = int(m.group(1))
            if k >= linear.POSE_KEY_BASE:
                return f"pose of view '{self.scene.views[k - linear.POSE_KEY_BASE].name}'"
            return self.vars.describe(min(k * self.layout.dim, self.vars.n_vars - 1))
        return msg.splitlines()[0] if msg else "unknown variable"


@dataclass
class LMSettings:
    """Iteration control of :func:`levenberg_marquardt` (see ``RefineConfig`` for the documented fields)."""

    max_iterations: int = 100
    rel_cost_tol: float = 1e-5
    rel_step_tol: float = 1e-5
    lambda_initial: float = 1e-4
    lambda_max: float = 1e10
    """A group whose step is rejected gets 10x the damping and is retried next iteration; once its damping
    exceeds this (relative to the Hessian diagonal: the step is then ~1e-10 of a Gauss-Newton step) no
    descent step exists at machine precision and the group counts as converged (GTSAM's
    ``lambdaUpperBound`` plays the same role)."""
    chord_steps: bool = True
    """After an accepted step, the next one reuses the last factored system with the new gradient (a chord
    step of Newton's method: no new Hessian, no new elimination), accepted like any LM step if it lowers the
    cost, and keeping the damping it was factored with. Only a chord step that lowers the cost by less than a
    quarter of what the step before it did (the stale Hessian still contracts fast: the decreases left after
    it then sum to under a third of its own) may end a solve by the convergence tests. Coupled graph: chord
    steps go on while they contract that fast; a chord step that raises the cost or contracts slower is
    followed by a step on a new linearisation. Data-only graph, per track group: a group's accepted full step
    is followed by one chord step, then a full step again (one factored system is kept: the last
    iteration's). Other graphs take no chord steps."""
    pose_freeze_tol: float = 1e-3
    """Free poses, Stage II: once an accepted pose step is below this many prior sigmas (every tangent
    coordinate), the poses are held and the remaining depth iterations run per variable (fixed-pose path)."""


def _terms_and_costs(graph: RefinementGraph, stage: int, theta, poses, jac=True, rows=None, prior_rows=None):
    term, cost, _ = (graph.stage1 if stage == 1 else graph.stage2)(theta, poses, jac, rows)
    terms, costs, owners = [term], [cost], [term.var[:, 0]]
    pts, pc, pown = graph.prior_terms(theta, jac)
    if pts and prior_rows is not None and graph.coupling is None:
        pt = pts[0]
        pts = [ResidualTerm(Linearized(pt.lin.r[prior_rows], pt.lin.J_theta[prior_rows] if jac else None),
                            pt.weight[prior_rows], pt.var[prior_rows])]
        pc, pown = pc[prior_rows], pown[prior_rows]
    terms += pts
    costs.append(pc); owners.append(pown)
    return terms, np.concatenate(costs), np.concatenate(owners).astype(np.int64)


def _group_max(x, groups, G):
    if G == len(x) and np.array_equal(groups, np.arange(G)):
        return x.copy()
    if len(x) and np.all(groups[1:] >= groups[:-1]):        # sorted labels: segment maxima
        starts = np.flatnonzero(np.r_[True, groups[1:] != groups[:-1]])
        out = np.zeros(G)
        out[groups[starts]] = np.maximum.reduceat(x, starts)
        return out
    out = np.zeros(G)
    np.maximum.at(out, groups, x)
    return out


def _remap(terms, slot_of_var):
    out = []
    for t in terms:
        v = t.var
        out.append(ResidualTerm(t.lin, t.weight, np.where(v >= 0, slot_of_var[np.maximum(v, 0)], -1), t.pose))
    return out


def _pixel_system(terms, n: int) -> node_schur.CoupledSystem:
    """J^T W J (CSR, summed from COO triplets) and -J^T W r of terms over pixel variables only (no nodes). The
    active set changes every iteration of the data-only pass, so a ``node_schur.SystemPattern`` (built for
    reuse) would be built anew each time: 13 patterns, 0.12 s of the 5-view demo scene's pass."""
    rows, cols, vals = [], [], []
    grad = np.zeros(n)
    f = 0.0
    for t in terms:
        if not len(t.weight):
            continue
        sw = np.sqrt(t.weight)
        Jt = t.lin.J_theta * sw[:, None, None]
        rw = t.lin.r * sw[:, None]
        f += float(np.sum(rw * rw))
        for a in range(Jt.shape[2]):
            va = t.var[:, a]
            ok = va >= 0
            grad += np.bincount(va[ok], np.einsum("nm,nm->n", Jt[:, :, a], rw)[ok], minlength=n)
            for b in range(Jt.shape[2]):
                vb = t.var[:, b]
                both = ok & (vb >= 0)
                rows.append(va[both]); cols.append(vb[both])
                vals.append(np.einsum("nm,nm->n", Jt[:, :, a], Jt[:, :, b])[both])
    cat = (lambda x, dt: np.concatenate(x).astype(dt, copy=False) if x else np.zeros(0, dt))  # noqa: E731
    A = sp.coo_matrix((cat(vals, np.float64), (cat(rows, np.int64), cat(cols, np.int64))), shape=(n, n)).tocsr()
    A.sum_duplicates()
    return node_schur.CoupledSystem(A, sp.csr_matrix((n, 0)), np.zeros((0, 0)), -grad, np.zeros(0), f)


class _StepFactor:
    """The factored system of one data-only step over the variables ``avars`` (of ``n``). ``solve(g)`` is the
    step for another right-hand side ``g`` (n,) = -J^T W r (a chord step): the tracks are independent, so a
    track whose ``g`` is zero does not move, and only tracks inside ``avars`` may have a non-zero ``g``."""

    def __init__(self, avars: np.ndarray, n: int, solve_local):
        self.avars, self.n, self.solve_local = avars, n, solve_local

    def solve(self, g: np.ndarray) -> np.ndarray:
        dx = np.zeros(self.n)
        dx[self.avars] = self.solve_local(np.ascontiguousarray(g[self.avars]))
        return dx


def _data_only(graph) -> bool:
    """The data-only graph with fixed poses: independent tracks (the chord steps' per-group path)."""
    return not graph.free_poses and graph.coupling is None and not graph.has_prior and not graph.vars.log_scale


def _track_step(graph, terms, avars, n, lam, groups, rep):
    """LM step of the data-only graph (fixed poses, no prior, no field: the data-only pass that the prior's
    noise model is fitted to). Its system is the pixel block alone, whose blocks are independent tracks
    (``node_schur.TrackSolver``: short tracks by the coupled steps' compiled Cholesky, the long ones by their
    banded Cholesky). At 9 views GTSAM's factor construction and elimination of these independent blocks took 1.5
    of the 2.2 s of that pass; the MAP graphs (coupled or not) are still eliminated by GTSAM."""
    V = graph.vars
    local = np.full(n, -1, np.int64)
    local[avars] = np.arange(len(avars))
    system = _pixel_system(_remap(terms, local), len(avars))
    dA = system.A.diagonal()
    g = system.g_d
    empty = ~(dA > 0)
    if empty.any():
        # the data-only graph's documented skip: no factor with non-zero weight sees it, so it is held
        rep.held_without_information = max(rep.held_without_information, int(empty.sum()))
        dA = np.where(empty, 1.0, dA)
        g = np.where(empty, 0.0, g)
    lam_v = lam[groups[avars]]
    new_diag = dA + lam_v * (dA + 1e-12) + 1e-12          # linear.damped's rule
    A = (system.A + sp.diags(new_diag - system.A.diagonal())).tocsr()
    ts = time.perf_counter()
    describe = lambda k: graph.describe_var(int(avars[k]))      # noqa: E731
    At = system.A
    if np.array_equal(At.indices, np.repeat(np.arange(len(avars)), np.diff(At.indptr))):   # unary terms: diagonal
        blk = node_schur.DiagonalBlock(new_diag, describe)            # (Stage II of the data-only graph)
    else:
        blk = node_schur.TrackSolver(A, V.component[avars], describe)
    dxs = blk.solve(g)
    rep.seconds_linear_solve += time.perf_counter() - ts
    dx = np.zeros(n)
    dx[avars] = dxs
    return dx, np.zeros((0, 6)), _StepFactor(avars, n, blk.solve)


def _block_step(graph, terms, act_var, pack_comp, lam, groups, priors, solver, rep):
    """LM step of the active variables through the block-sparse system (GTSAM elimination or SciPy)."""
    n = len(act_var)
    avars = np.flatnonzero(act_var)
    if solver == "gtsam" and _data_only(graph):
        return _track_step(graph, terms, avars, n, lam, groups, rep)
    slot_local, n_slots, n_last = graph.pack(avars)
    slot_of_var = np.full(n, -1, np.int64)
    slot_of_var[avars] = slot_local
    layout = KeyLayout(n_slots, graph.layout.dim, graph.layout.n_poses,
                       graph.layout.colamd or (not graph.vars.log_scale and n_slots and
                                               np.bincount(pack_comp[avars]).max() > graph.layout.dim),
                       n_last)
    var_at = np.full(n_slots, -1, np.int64)
    var_at[slot_local] = avars
    # With a unary prior every variable has information; without one (the data-only graph), a variable
    # whose every factor has zero weight (all its Stage II halves behind a camera) is held: documented skip.
    empty = None if graph.has_prior else []
    system = linear.accumulate(_remap(terms, slot_of_var), layout, slot_local,
                               lambda sl: graph.describe_var(int(var_at[sl])), empty)
    if empty:
        rep.held_without_information = max(rep.held_without_information, len(empty))
    lam_slot = np.zeros(n_slots)
    lam_slot[slot_local] = lam[groups[avars]]
    dsys = linear.damped(system, layout, lam_slot, float(lam[0]) if graph.free_poses else 0.0)
    ts = time.perf_counter()
    factor = None
    if solver == "gtsam":
        dxs, dp, _ = linear.solve(dsys, layout, priors, graph.describe_key)
    else:
        kept = [] if _data_only(graph) else None
        dxs, dp = linear.solve_scipy(dsys, layout, kept)
        if kept:
            lu, n_rows = kept[0], layout.n_keys * layout.dim

            def solve_local(g_act):
                b = np.zeros(n_rows)
                b[slot_local] = g_act
                return lu.solve(b)[slot_local]
            factor = _StepFactor(avars, n, solve_local)
    rep.seconds_linear_solve += time.perf_counter() - ts
    rep.n_factors_gtsam = max(rep.n_factors_gtsam, layout.n_keys)
    dx = np.zeros(n)
    dx[avars] = dxs[slot_local]
    return dx, dp, factor


def _build_pattern(graph: RefinementGraph, stage: int, poses: list) -> node_schur.SystemPattern:
    theta = np.r_[graph.vars.theta0, np.zeros(graph.coupling.n_nodes)]    # any values: only the structure counts
    terms, _, _ = _terms_and_costs(graph, stage, theta, poses, jac=False)
    return node_schur.SystemPattern(terms, graph.vars.n_vars, graph.coupling.n_nodes)


def levenberg_marquardt(graph: RefinementGraph, stage: int, theta: np.ndarray, poses: list,
                        settings: LMSettings, groups: Optional[np.ndarray], solver: str = "gtsam",
                        log=None, patterns: Optional[node_schur.PatternCache] = None,
                        stage_cost: Optional[np.ndarray] = None):
    """Minimise Stage ``stage`` (1 or 2) from (theta, poses); returns (theta, poses, StageReport).

    ``groups`` (n_vars,) labels independent variable groups (None or free poses = one group). Each
    iteration only the correspondences and variables of still-active groups are linearised and solved.
    ``solver`` = 'gtsam' (GTSAM elimination; the product path) or 'scipy' (benchmark reference).
    ``patterns``: coupled graph, sparsity patterns to reuse (e.g. across the passes of one refinement).
    ``stage_cost``: without iterations (``max_iterations`` 0), the stage's cost per row at (theta, poses) as
    its evaluation over all rows returns it, when the caller has it: only the priors are then evaluated.
    """
    t0 = time.perf_counter()
    rep = StageReport()
    V = graph.vars
    theta = theta.copy()
    n = len(theta)
    groups_in = groups
    if groups is None or graph.free_poses or graph.coupling is not None:
        groups = np.zeros(n, np.int64)   # the correction field couples every variable of a view group
    G = int(groups.max()) + 1 if n else 1
    pack_comp = graph.pack_components()
    # block ownership: a block belongs to the group of its first variable (Stage I: both are in one group)
    owner_blocks = V.var_a if stage == 1 else np.r_[V.var_a, V.var_b]
    # Coupled graph: one group, so the rows never change and the evaluation at an accepted point is the next
    # iteration's linearisation (the same call on the same values); it is kept instead of computed again.
    keep_terms = graph.coupling is not None
    # no iteration (Stage II off): only the cost is needed, not the Jacobians
    if stage_cost is not None and settings.max_iterations == 0:
        # the same concatenation as _terms_and_costs; rows come in obs order (sorted by pair)
        _, pc, pown = graph.prior_terms(theta, False)
        terms_here, cost = None, np.concatenate([stage_cost, pc])
        owner = np.concatenate([owner_blocks, pown]).astype(np.int64)
    else:
        terms_here, cost, owner = _terms_and_costs(graph, stage, theta, poses,
                                                   jac=keep_terms and settings.max_iterations > 0)
    priors, pcost = graph.pose_priors(poses)
    gcost = np.bincount(groups[owner], cost, minlength=G)
    gcost[0] += pcost
    rep.cost_initial = float(gcost.sum())
    lam = np.full(G, settings.lambda_initial)
    active = np.ones(G, bool)
    it = 0
    schur = graph.free_poses and stage == 2 and solver == "gtsam"
    patterns = patterns if patterns is not None else node_schur.PatternCache()  # reused across iterations
    chord, last_dec = False, np.inf       # coupled graph: whether this step reuses the last factors
    # data-only graph, per group: whether this step is a chord step, and the relative decrease of its last
    # full step; the factored system of the last iteration's full steps
    chord_g, last_dec_g, factor = np.zeros(G, bool), np.full(G, np.inf), None
    for it in range(1, settings.max_iterations + 1):
        act_var = active[groups]
        rows = active[groups[owner_blocks]]
        prior_rows = act_var[:V.n_vars] if graph.has_prior else None
        terms = terms_here if keep_terms else _terms_and_costs(graph, stage, theta, poses, True, rows, prior_rows)[0]
        if graph.coupling is not None:
            # Coupled graph: the per-pixel depths eliminate onto the field nodes in closed form, GTSAM
            # eliminates the node system (factors.node_schur)
            ts = time.perf_counter()
            if chord:
                dd, dc = patterns.last_step.solve(*node_schur.gradient(terms, V.n_vars, graph.coupling.n_nodes))
            else:
                if patterns.system is None:
                    patterns.system = graph.coupled_pattern(stage, poses)
                pat = patterns.system_pattern(terms, V.n_vars, graph.coupling.n_nodes)
                system = node_schur.accumulate(terms, V.n_vars, graph.coupling.n_nodes, pat)
                dd, dc = node_schur.solve(system, V.component, lam[groups][:V.n_vars], float(lam[0]),
                                          describe=graph.describe_var, cache=patterns, solver=solver)
            dx, dp = np.r_[dd, dc], np.zeros((0, 6))
            rep.seconds_linear_solve += time.perf_counter() - ts
        elif schur:
            # Free poses, every block sees one depth (Stage II): eliminate the depths onto the poses in
            # closed form; GTSAM solves the 6N pose system with the priors (linear.solve_pose_schur).
            ts = time.perf_counter()
            system = linear.accumulate_pose_schur(terms, n, graph.layout.n_poses)
            dx, dp = linear.solve_pose_schur(system, graph.layout, lam[groups], float(lam[0]), priors,
                                             graph.describe_key)
            rep.seconds_linear_solve += time.perf_counter() - ts
            rep.n_factors_gtsam = max(rep.n_factors_gtsam, len(priors) * (len(priors) + 3) // 2)
        else:
            chord_g &= active
            chord_v = chord_g[groups]
            full_v = act_var & ~chord_v
            dx, dp, new_factor = np.zeros(n), np.zeros((0, 6)), None
            if full_v.any():
                dx, dp, new_factor = _block_step(graph, terms, full_v, pack_comp, lam, groups, priors, solver, rep)
            if chord_v.any():
                # the gradient of the chord groups' rows only (a track's rows touch only its own variables)
                ts = time.perf_counter()
                dx += factor.solve(np.where(chord_v, node_schur.gradient(terms, n, 0)[0], 0.0))
                rep.seconds_linear_solve += time.perf_counter() - ts
        new_theta = theta + dx
        new_poses = graph.retract_poses(poses, dp)
        nterms, ncost, nown = _terms_and_costs(graph, stage, new_theta, new_poses, keep_terms, rows, prior_rows)
        npriors, npcost = graph.pose_priors(new_poses)
        ngcost = np.bincount(groups[nown], ncost, minlength=G)
        ngcost[0] += npcost
        ngcost[~active] = gcost[~active]
        accept = active & (ngcost <= gcost)
        rel_dec = (gcost - ngcost) / np.maximum(gcost, 1e-300)
        # step sizes over the active groups' variables only (late iterations hold a few groups)
        av = np.flatnonzero(act_var) if not act_var.all() else slice(None)
        scale = np.abs(dx[av]) if V.log_scale else np.abs(dx[av]) / np.maximum(np.abs(theta[av]), 1.0)
        step = _group_max(scale, groups[av], G)
        if graph.free_poses and len(dp):
            step[0] = max(step[0], float(np.abs(dp).max()))
        acc_v = accept[groups]
        theta[acc_v] = new_theta[acc_v]
        if keep_terms and accept[0]:
            terms_here = nterms
        if graph.free_poses and accept[0]:
            poses, priors = new_poses, npriors
            theta, poses, pc_new = graph.align_gauge(theta, poses, stage)
            if pc_new is not None:
                ngcost[0] += pc_new - npcost
                priors, _ = graph.pose_priors(poses)
            pose_step = float(np.max(np.abs(dp) / graph.pose_sigma_vector)) if len(dp) else 0.0
        gcost = np.where(accept, ngcost, gcost)
        done = accept & ((rel_dec < settings.rel_cost_tol) | (step < settings.rel_step_tol))
        if graph.coupling is None and not schur:
            # data-only chord steps, per group: they keep the damping they were factored with, only a fast
            # one may end a group, and a group's accepted full step is followed by a chord step
            stepped = chord_g.copy()
            fast = accept & (rel_dec < 0.25 * last_dec_g)
            done &= ~stepped | fast
            rep.chord_steps += int((stepped & accept).any())
            lam = np.where(stepped, lam, np.where(accept, np.maximum(lam / 10.0, 1e-12), lam * 10.0))
            last_dec_g = np.where(accept & ~stepped, rel_dec, last_dec_g)
            chord_g = (settings.chord_steps and new_factor is not None) & accept & ~stepped & active
            factor = new_factor if new_factor is not None else factor
        elif not chord:                   # a chord step used the last step's damping: it keeps it
            lam = np.where(accept, np.maximum(lam / 10.0, 1e-12), lam * 10.0)
        if graph.coupling is not None and settings.chord_steps:
            # one group; a chord step that contracted too slowly cannot say the solve has converged
            fast = bool(accept[0]) and (not chord or rel_dec[0] < 0.25 * last_dec)
            rep.chord_steps += int(chord and accept[0])
            if chord and not fast:
                done[:] = False
            chord, last_dec = fast, (float(rel_dec[0]) if accept[0] else last_dec)
        # A rejected group is never stopped for that: it retries with 10x the damping. It stops only on
        # an accepted step that converged, or when no descent step exists even at lambda_max.
        done |= active & (lam > settings.lambda_max)
        active &= ~done
        total = gcost.sum()
        if log is not None:
            log(f"stage {stage} iter {it}: cost {total:.6g}, active groups {int(active.sum())}/{G}")
        if not active.any():
            break
        if schur and accept[0] and pose_step < settings.pose_freeze_tol and it < settings.max_iterations:
            # Poses have converged; what is left is the depths' Huber tail, which is separable per variable
            # with the poses fixed: finish it on the fixed-pose graph, whose groups stop one by one.
            rest = LMSettings(settings.max_iterations - it, settings.rel_cost_tol, settings.rel_step_tol,
                              float(lam[0]), settings.lambda_max)
            theta, _, rep2 = levenberg_marquardt(graph.with_fixed_poses(), stage, theta, poses, rest,
                                                 groups_in if groups_in is not None else np.arange(n), solver, log)
            rep.iterations = it + rep2.iterations
            rep.cost_final = float(rep2.cost_final + graph.pose_priors(poses)[1])
            rep.converged_share = rep2.converged_share
            rep.seconds_linear_solve += rep2.seconds_linear_solve
            rep.n_factors_gtsam = max(rep.n_factors_gtsam, rep2.n_factors_gtsam)
            rep.seconds = time.perf_counter() - t0
            return theta, poses, rep
    patterns.last_step = None          # this solve's factors (the next solve starts with a full step)
    rep.iterations = it
    rep.cost_final = float(gcost.sum())
    rep.converged_share = float(1.0 - active.mean())
    rep.seconds = time.perf_counter() - t0
    return theta, poses, rep
