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
move on, and converged groups stop changing. With free poses there is one group.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import gtsam
import numpy as np

from mg_factor.factors import linear
from mg_factor.factors.consistency import Linearized, stage1_linearize, stage2_linearize
from mg_factor.factors.linear import KeyLayout, ResidualTerm
from mg_factor.factors.robust import huber_loss, huber_weight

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
                 key_dim: int = 16):
        self.scene, self.obs, self.vars = scene, obs, variables
        self.delta_3d, self.delta_2d = float(delta_3d_m), float(delta_2d_px)
        self.K = [v.K for v in scene.views]
        self.poses0 = [v.T_world_cam.copy() for v in scene.views]
        self.free_poses = pose_sigma is not None
        self.pose_sigma = pose_sigma
        self.prior_sigma = log_scale_prior_sigma if variables.log_scale else None
        N = len(scene) if self.free_poses else 0
        if variables.log_scale:
            self.layout = KeyLayout(variables.n_vars, 1, N, colamd=True)
        else:
            self.layout = KeyLayout(variables.n_vars, int(key_dim), N, colamd=False)
        if self.free_poses:
            rot, trans = pose_sigma
            self.pose_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([rot] * 3 + [trans] * 3, float))

    # ------------------------------------------------------------------ endpoints
    def _z(self, theta):
        o, v = self.obs, self.vars
        za, dza = v.depth(theta, v.var_a, v.z0_a)
        zb, dzb = v.depth(theta, v.var_b, v.z0_b)
        return za, dza, zb, dzb

    # ------------------------------------------------------------------ Stage I
    def stage1(self, theta, poses, jac: bool = True):
        """(ResidualTerm, cost per correspondence (M,), residual norm in metres (M,))."""
        o = self.obs
        za, dza, zb, dzb = self._z(theta)
        M = len(o)
        r = np.empty((M, 3)); Jt = np.empty((M, 3, 2))
        Jp = np.empty((M, 3, 2, 6)) if (jac and self.free_poses) else None
        for i, j, sl in o.pairs:
            lin = stage1_linearize(za[sl], dza[sl], o.ray_a[sl], poses[i], zb[sl], dzb[sl], o.ray_b[sl], poses[j],
                                   with_pose=Jp is not None)
            r[sl], Jt[sl] = lin.r, lin.J_theta
            if Jp is not None:
                Jp[sl] = lin.J_pose
        e = np.linalg.norm(r, axis=1)
        bad = (za <= 0) | (zb <= 0)
        cost = o.q * huber_loss(e, self.delta_3d)
        cost[bad] = o.q[bad] * huber_loss(np.full(bad.sum(), 1e3), self.delta_3d)
        w = o.q * huber_weight(e, self.delta_3d)
        w[bad] = 0.0
        term = ResidualTerm(Linearized(r, Jt, Jp), w, np.stack([self.vars.var_a, self.vars.var_b], 1),
                            np.stack([o.view_a, o.view_b], 1) if Jp is not None else None)
        return term, cost, e

    # ------------------------------------------------------------------ Stage II
    def stage2(self, theta, poses, jac: bool = True):
        """(ResidualTerm over the 2M halves [a->b rows, then b->a rows], cost (2M,), error norm px (2M,))."""
        o, v = self.obs, self.vars
        za, dza, zb, dzb = self._z(theta)
        M = len(o)
        r = np.empty((2 * M, 2)); Jt = np.empty((2 * M, 2, 1)); zt = np.empty(2 * M)
        Jp = np.empty((2 * M, 2, 2, 6)) if (jac and self.free_poses) else None
        for i, j, sl in o.pairs:
            for s, t, z, dz, d, x, off in ((i, j, za, dza, o.ray_a, o.uv_b, 0), (j, i, zb, dzb, o.ray_b, o.uv_a, M)):
                lin, zt_ = stage2_linearize(z[sl], dz[sl], d[sl], poses[s], self.K[t], poses[t], x[sl],
                                            with_pose=Jp is not None)
                rs = slice(sl.start + off, sl.stop + off)
                r[rs], Jt[rs], zt[rs] = lin.r, lin.J_theta, zt_
                if Jp is not None:
                    Jp[rs] = lin.J_pose
        q2 = np.r_[o.q, o.q]
        e = np.linalg.norm(r, axis=1)
        bad = (zt <= 1e-6) | (np.r_[za, zb] <= 0)
        e[bad] = BEHIND_CAMERA_PX
        cost = q2 * huber_loss(e, self.delta_2d)
        w = q2 * huber_weight(e, self.delta_2d)
        w[bad] = 0.0
        r[bad] = 0.0
        pose = None
        if Jp is not None:
            pose = np.concatenate([np.stack([o.view_a, o.view_b], 1), np.stack([o.view_b, o.view_a], 1)])
        term = ResidualTerm(Linearized(r, Jt, Jp), w, np.r_[v.var_a, v.var_b][:, None], pose)
        return term, cost, e

    # ------------------------------------------------------------------ priors
    def prior_term(self, theta):
        if self.prior_sigma is None:
            return None, np.zeros(0)
        s = self.prior_sigma
        n = len(theta)
        r = (theta / s)[:, None]
        term = ResidualTerm(Linearized(r, np.full((n, 1, 1), 1.0 / s)), np.ones(n), np.arange(n)[:, None])
        return term, 0.5 * r[:, 0] ** 2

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

    def retract_poses(self, poses, dp):
        if not self.free_poses:
            return poses
        return [gtsam.Pose3(T).retract(d).matrix() for T, d in zip(poses, dp)]

    def describe_key(self, msg: str) -> str:
        import re
        m = re.search(r"variable.*?(\d+)", msg)
        if m:
            k = int(m.group(1))
            if k >= self.layout.n_keys:
                return f"pose of view '{self.scene.views[k - self.layout.n_keys].name}'"
            return self.vars.describe(min(k * self.layout.dim, self.vars.n_vars - 1))
        return msg.splitlines()[0] if msg else "unknown variable"


@dataclass
class LMSettings:
    """Iteration control of :func:`levenberg_marquardt` (see ``RefineConfig`` for the documented fields)."""

    max_iterations: int = 100
    rel_cost_tol: float = 1e-5
    rel_step_tol: float = 1e-5
    lambda_initial: float = 1e-4
    lambda_max: float = 1e8


def _terms_and_costs(graph: RefinementGraph, stage: int, theta, poses, jac=True):
    term, cost, _ = (graph.stage1 if stage == 1 else graph.stage2)(theta, poses, jac)
    terms, costs, owners = [term], [cost], [term.var[:, 0]]
    pt, pc = graph.prior_term(theta)
    if pt is not None:
        terms.append(pt); costs.append(pc); owners.append(pt.var[:, 0])
    return terms, np.concatenate(costs), np.concatenate(owners)


def levenberg_marquardt(graph: RefinementGraph, stage: int, theta: np.ndarray, poses: list,
                        settings: LMSettings, groups: Optional[np.ndarray], solver: str = "gtsam",
                        log=None):
    """Minimise Stage ``stage`` (1 or 2) from (theta, poses); returns (theta, poses, StageReport).

    ``groups`` (n_vars,) labels independent variable groups (None or free poses = one group).
    ``solver`` = 'gtsam' (GTSAM elimination; the product path) or 'scipy' (benchmark reference).
    """
    t0 = time.perf_counter()
    rep = StageReport()
    layout = graph.layout
    theta = theta.copy()
    if groups is None or graph.free_poses:
        groups = np.zeros(len(theta), np.int64)
    G = int(groups.max()) + 1 if len(groups) else 1
    _, cost, owner = _terms_and_costs(graph, stage, theta, poses, jac=False)
    priors, pcost = graph.pose_priors(poses)
    gcost = np.bincount(groups[owner], cost, minlength=G)
    gcost[0] += pcost
    rep.cost_initial = float(gcost.sum())
    lam = np.full(G, settings.lambda_initial)
    active = np.ones(G, bool)
    it = 0
    for it in range(1, settings.max_iterations + 1):
        terms, _, _ = _terms_and_costs(graph, stage, theta, poses)
        system = linear.accumulate(terms, layout)
        dsys = linear.damped(system, layout, lam[groups], float(lam[0]) if graph.free_poses else 0.0)
        ts = time.perf_counter()
        if solver == "gtsam":
            dx, dp, _ = linear.solve(dsys, layout, priors, graph.describe_key)
        else:
            dx, dp = linear.solve_scipy(dsys, layout)
        rep.seconds_linear_solve += time.perf_counter() - ts
        dx[~active[groups]] = 0.0
        new_theta = theta + dx
        new_poses = graph.retract_poses(poses, dp)
        _, ncost, _ = _terms_and_costs(graph, stage, new_theta, new_poses, jac=False)
        npriors, npcost = graph.pose_priors(new_poses)
        ngcost = np.bincount(groups[owner], ncost, minlength=G)
        ngcost[0] += npcost
        accept = active & (ngcost <= gcost)
        rel_dec = (gcost - ngcost) / np.maximum(gcost, 1e-300)
        step = np.zeros(G)
        scale = np.abs(dx) / np.maximum(np.abs(theta), 1.0) if not graph.vars.log_scale else np.abs(dx)
        np.maximum.at(step, groups, scale)
        if graph.free_poses:
            step[0] = max(step[0], float(np.abs(dp).max()) if len(dp) else 0.0)
        acc_v = accept[groups]
        theta[acc_v] = new_theta[acc_v]
        if graph.free_poses and accept[0]:
            poses, priors = new_poses, npriors
        gcost = np.where(accept, ngcost, gcost)
        done = accept & ((rel_dec < settings.rel_cost_tol) | (step < settings.rel_step_tol))
        lam = np.where(accept, np.maximum(lam / 10.0, 1e-12), lam * 10.0)
        done |= active & (lam > settings.lambda_max)
        active &= ~done
        if log is not None:
            log(f"stage {stage} iter {it}: cost {gcost.sum():.6g}, active groups {int(active.sum())}/{G}")
        if not active.any():
            break
    rep.iterations = it
    rep.cost_final = float(gcost.sum())
    rep.converged_share = float(1.0 - active.mean())
    rep.seconds = time.perf_counter() - t0
    return theta, poses, rep
